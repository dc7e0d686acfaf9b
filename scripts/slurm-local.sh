#!/usr/bin/env bash
# A private single-machine Slurm for tests and for trying `msder reconstruct --slurm`:
#   bash scripts/slurm-local.sh start   # installs Debian's slurmctld, slurmd and munge when missing (needs root),
#                                       # writes its own config, state and logs under $MSDER_SLURM_DIR
#                                       # (default /tmp/msder-slurm), starts munged, slurmctld and slurmd
#   bash scripts/slurm-local.sh stop    # stops only what `start` started (the pids it recorded)
#   bash scripts/slurm-local.sh env     # prints the environment a client needs (eval "$(... env)")
# MSDER_SLURM_PORT (default 16817) and the next port are slurmctld's and slurmd's: give each private cluster its own.
# The node's CPUs and memory are read off the machine. Clients find it through SLURM_CONF (printed by `env`).
set -euo pipefail
dir="${MSDER_SLURM_DIR:-/tmp/msder-slurm}"
conf="$dir/slurm.conf"

need_root() {
    if [ "$(id -u)" != 0 ]; then
        echo "slurm-local.sh: starting slurmd needs root (it runs jobs as their users)" >&2
        exit 1
    fi
}

install_missing() {
    if command -v slurmctld >/dev/null && command -v slurmd >/dev/null && command -v munged >/dev/null \
        && command -v sbatch >/dev/null; then
        return
    fi
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq
    apt-get install -y -qq --no-install-recommends slurmctld slurmd slurm-client munge >/dev/null
}

running() { [ -f "$1" ] && kill -0 "$(cat "$1")" 2>/dev/null; }

start() {
    need_root
    install_missing
    if running "$dir/slurmctld.pid" && running "$dir/slurmd.pid"; then
        echo "already running (state in $dir)"
        return
    fi
    mkdir -p "$dir"/{state,spool,log,munge}
    chmod 700 "$dir/munge"
    host="$(hostname -s)"
    cpus="$(nproc)"
    # Leave the operating system a share of the memory, as a real node would.
    mem_mb=$(( $(awk '/MemTotal/ {print $2}' /proc/meminfo) / 1024 * 9 / 10 ))
    if [ ! -f "$dir/munge/munge.key" ]; then
        dd if=/dev/urandom of="$dir/munge/munge.key" bs=1024 count=1 status=none
        chmod 400 "$dir/munge/munge.key"
    fi
    # munged refuses keys and sockets that others may write; as root it runs as root here (--force for the
    # permissions of a temp dir).
    munged --key-file="$dir/munge/munge.key" --socket="$dir/munge/munge.socket" \
        --pid-file="$dir/munge/munged.pid" --log-file="$dir/log/munged.log" --seed-file="$dir/munge/seed" \
        --force
    cat > "$conf" <<EOF
# Written by scripts/slurm-local.sh: a private one-node cluster.
ClusterName=msder-local
SlurmctldHost=$host
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
AuthInfo=socket=$dir/munge/munge.socket
CredType=cred/munge
StateSaveLocation=$dir/state
SlurmdSpoolDir=$dir/spool
SlurmctldPidFile=$dir/slurmctld.pid
SlurmdPidFile=$dir/slurmd.pid
SlurmctldLogFile=$dir/log/slurmctld.log
SlurmdLogFile=$dir/log/slurmd.log
SlurmctldPort=${MSDER_SLURM_PORT:-16817}
SlurmdPort=$(( ${MSDER_SLURM_PORT:-16817} + 1 ))
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
SchedulerType=sched/backfill
SchedulerParameters=kill_invalid_depend
ReturnToService=2
MpiDefault=none
MinJobAge=3600
KillWait=5
InactiveLimit=0
SlurmctldTimeout=30
SlurmdTimeout=30
DefMemPerCPU=$(( mem_mb / cpus ))
NodeName=$host CPUs=$cpus RealMemory=$mem_mb State=UNKNOWN
PartitionName=local Nodes=$host Default=YES MaxTime=INFINITE State=UP OverSubscribe=NO
EOF
    # A leftover state of an earlier cluster in this folder would bring back its jobs: start clean.
    rm -rf "$dir/state"/* "$dir/spool"/*
    SLURM_CONF="$conf" slurmctld -f "$conf" -i
    SLURM_CONF="$conf" slurmd -f "$conf"
    for _ in $(seq 1 60); do
        if SLURM_CONF="$conf" sinfo -h -o %T 2>/dev/null | grep -Eq '^(idle|mixed|allocated)'; then
            echo "Slurm is up: node $host, $cpus CPUs, $mem_mb MB (state in $dir; export SLURM_CONF=$conf)"
            return
        fi
        sleep 0.5
    done
    echo "Slurm did not come up; logs in $dir/log" >&2
    tail -n 20 "$dir"/log/*.log >&2 || true
    exit 1
}

stop() {
    for p in slurmd slurmctld; do
        if running "$dir/$p.pid"; then
            kill "$(cat "$dir/$p.pid")" || true
        fi
    done
    if running "$dir/munge/munged.pid"; then
        kill "$(cat "$dir/munge/munged.pid")" || true
    fi
    for _ in $(seq 1 20); do
        running "$dir/slurmd.pid" || running "$dir/slurmctld.pid" || running "$dir/munge/munged.pid" || break
        sleep 0.5
    done
    echo "stopped the Slurm in $dir"
}

case "${1:-}" in
    start) start ;;
    stop) stop ;;
    env) echo "export SLURM_CONF=$conf" ;;
    *) echo "usage: $0 start|stop|env" >&2; exit 2 ;;
esac
