//! Weights files: safetensors with the architecture in the metadata, checked name by name and shape by shape
//! on load; plain tensors for inference or a VarMap for training.

use super::model::{Architecture, MsderNet};
use crate::error::{Error, Result};
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use std::collections::HashMap;
use std::path::Path;

/// Weights: a VarMap (trainable) or plain tensors (inference, no graph kept).
#[derive(Debug)]
pub struct Weights {
    pub arch: Architecture,
    pub metadata: HashMap<String, String>,
    pub tensors: HashMap<String, Tensor>,
}

const ARCH_KEY: &str = "msder.architecture";

/// Names and shapes the architecture needs, from a throwaway VarMap.
pub fn expected_shapes(arch: &Architecture) -> candle_core::Result<Vec<(String, Vec<usize>)>> {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    MsderNet::new(arch, vb)?;
    let data = vm.data().lock().expect("varmap lock");
    let mut v: Vec<(String, Vec<usize>)> = data
        .iter()
        .map(|(k, t)| (k.clone(), t.dims().to_vec()))
        .collect();
    v.sort();
    Ok(v)
}

impl Weights {
    /// A randomly initialised model (Kaiming-uniform weights, small uniform biases), deterministic for a seed.
    pub fn random(arch: &Architecture, seed: u64) -> Result<Weights> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut tensors = HashMap::new();
        for (name, shape) in expected_shapes(arch).map_err(|e| Error::Other(e.to_string()))? {
            let n: usize = shape.iter().product();
            let fan_in: usize = if shape.len() == 4 {
                shape[1] * shape[2] * shape[3]
            } else {
                shape.iter().product::<usize>().max(1)
            };
            let bound = if name.ends_with(".weight") {
                (6.0 / fan_in as f64).sqrt()
            } else {
                1.0 / (fan_in as f64).sqrt() * 0.1
            };
            let vals: Vec<f32> = (0..n)
                .map(|_| rng.random_range(-bound..bound) as f32)
                .collect();
            let t = Tensor::from_vec(vals, shape, &Device::Cpu)
                .map_err(|e| Error::Other(e.to_string()))?;
            tensors.insert(name, t);
        }
        let mut metadata = HashMap::new();
        metadata.insert("msder.init".into(), format!("random seed {seed}"));
        Ok(Weights {
            arch: arch.clone(),
            metadata,
            tensors,
        })
    }

    /// Reads a weights file, checking its architecture metadata and every tensor's name and shape.
    pub fn load(path: &Path) -> Result<Weights> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        Self::from_bytes(&bytes, path)
    }

    /// Parses weights already in memory (`path` names them in errors).
    pub fn from_bytes(bytes: &[u8], path: &Path) -> Result<Weights> {
        let (_, meta) = safetensors::SafeTensors::read_metadata(bytes)
            .map_err(|e| Error::format(path, format!("not a safetensors file: {e}")))?;
        let metadata = meta.metadata().clone().unwrap_or_default();
        let arch_json = metadata.get(ARCH_KEY).ok_or_else(|| {
            Error::format(
                path,
                format!("no '{ARCH_KEY}' in the metadata: not an msder model"),
            )
        })?;
        let arch: Architecture = serde_json::from_str(arch_json)
            .map_err(|e| Error::format(path, format!("unreadable architecture metadata: {e}")))?;
        let tensors = candle_core::safetensors::load_buffer(bytes, &Device::Cpu)
            .map_err(|e| Error::format(path, format!("cannot read tensors: {e}")))?;
        let expected = expected_shapes(&arch).map_err(|e| Error::Other(e.to_string()))?;
        for (name, shape) in &expected {
            match tensors.get(name) {
                None => return Err(Error::format(path, format!("missing tensor {name}"))),
                Some(t) if t.dims() != shape.as_slice() => {
                    return Err(Error::format(
                        path,
                        format!(
                            "tensor {name} has shape {:?}, the architecture needs {shape:?}",
                            t.dims()
                        ),
                    ))
                }
                Some(t) if t.dtype() != DType::F32 => {
                    return Err(Error::format(path, format!("tensor {name} is not f32")))
                }
                _ => {}
            }
        }
        if let Some(extra) = tensors
            .keys()
            .find(|k| !expected.iter().any(|(n, _)| n == *k))
        {
            return Err(Error::format(
                path,
                format!("unexpected tensor {extra} for this architecture"),
            ));
        }
        Ok(Weights {
            arch,
            metadata,
            tensors,
        })
    }

    /// Checks the file's architecture against the configured one.
    pub fn check_architecture(&self, wanted: &Architecture, path: &Path) -> Result<()> {
        if &self.arch != wanted {
            return Err(Error::format(
                path,
                format!(
                    "model architecture {} differs from the configured [depth.architecture] {}",
                    serde_json::to_string(&self.arch).unwrap_or_default(),
                    serde_json::to_string(wanted).unwrap_or_default()
                ),
            ));
        }
        Ok(())
    }

    /// Writes the weights with the architecture (and any other metadata) atomically.
    pub fn save(&self, path: &Path) -> Result<()> {
        let mut meta = self.metadata.clone();
        meta.insert(
            ARCH_KEY.into(),
            serde_json::to_string(&self.arch).expect("architecture serialises"),
        );
        meta.insert("msder.format".into(), "1".into());
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        }
        let tmp = path.with_extension("safetensors.tmp");
        let mut items: Vec<(&String, &Tensor)> = self.tensors.iter().collect();
        items.sort_by(|a, b| a.0.cmp(b.0));
        safetensors::tensor::serialize_to_file(items, Some(meta), &tmp)
            .map_err(|e| Error::Other(format!("{}: cannot write: {e}", path.display())))?;
        std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
    }

    /// An inference network (no gradient tracking) on `device`.
    pub fn network(&self, device: &Device) -> Result<MsderNet> {
        let ts: HashMap<String, Tensor> = self
            .tensors
            .iter()
            .map(|(k, t)| Ok((k.clone(), t.to_device(device)?.detach())))
            .collect::<candle_core::Result<_>>()
            .map_err(|e| Error::Other(e.to_string()))?;
        let vb = VarBuilder::from_tensors(ts, DType::F32, device);
        MsderNet::new(&self.arch, vb).map_err(|e| Error::Other(e.to_string()))
    }

    /// A trainable VarMap holding these weights, and the network built on it.
    pub fn trainable(&self, device: &Device) -> Result<(VarMap, MsderNet)> {
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, device);
        let net = MsderNet::new(&self.arch, vb).map_err(|e| Error::Other(e.to_string()))?;
        {
            let data = vm.data().lock().expect("varmap lock");
            for (name, var) in data.iter() {
                let t = self
                    .tensors
                    .get(name)
                    .ok_or_else(|| Error::Other(format!("missing tensor {name}")))?;
                var.set(
                    &t.to_device(device)
                        .map_err(|e| Error::Other(e.to_string()))?,
                )
                .map_err(|e| Error::Other(e.to_string()))?;
            }
        }
        Ok((vm, net))
    }

    /// Copies the current values of a VarMap back into plain tensors.
    pub fn from_varmap(
        arch: &Architecture,
        vm: &VarMap,
        metadata: HashMap<String, String>,
    ) -> Weights {
        let data = vm.data().lock().expect("varmap lock");
        let tensors = data
            .iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().detach()))
            .collect();
        Weights {
            arch: arch.clone(),
            metadata,
            tensors,
        }
    }
}
