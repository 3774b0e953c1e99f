//! The command line's flags, one file per command: each parses into the library's options
//! and calls it (the library itself has no clap types).
pub mod ablate;
pub mod data_info;
pub mod diagnose;
pub mod eval;
pub mod gen_data;
pub mod grad_dump;
pub mod plan;
pub mod pretrain;
pub mod train;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// A flag Ctrl-C sets (with `msg` on stderr) for a long command to stop at its next step
/// boundary; a second Ctrl-C exits at once with status 130.
pub fn stop_on_ctrl_c(msg: &'static str) -> Arc<AtomicBool> {
    let stop = Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    let _ = ctrlc::set_handler(move || {
        if flag.swap(true, Ordering::SeqCst) {
            // (the warm start's compiles end first: at most one pipeline each)
            crate::device::stop_warm_start();
            std::process::exit(130);
        }
        eprintln!("\nntr: Ctrl-C: {msg}");
    });
    stop
}
