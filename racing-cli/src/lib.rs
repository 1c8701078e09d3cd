#![doc = include_str!("../README.md")]
//! The command line's shared code: [`default_threads_to_all_cores`], the arguments several
//! binaries take ([`args`]), plots ([`plot`]), the
//! live-flight server of `fly --serve` ([`serve`]) and the training campaign ([`campaign`]).
//! The racing application itself (training runs, flights, evaluation) is the `racing` crate.
pub mod args;
pub mod campaign;
pub mod plot;
pub mod serve;

/// Sets `RAYON_NUM_THREADS` to the number of cores this machine has, unless the user set it.
/// Call first thing in `main`: candle reads it before its first matmul (left unset, it
/// re-reads /proc/cpuinfo on every matmul), and rayon sizes its pool from it.
pub fn default_threads_to_all_cores() {
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        std::env::set_var("RAYON_NUM_THREADS", cores.to_string());
    }
}
