#![allow(clippy::neg_cmp_op_on_partial_ord)]
//! The `msder` command line: a thin layer over the library, one subcommand per pipeline stage.

mod cli;

fn main() {
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("info"))
        .format_timestamp(None)
        .format_target(false)
        .init();
    if let Err(e) = cli::run() {
        eprintln!("error: {e}");
        std::process::exit(1);
    }
}
