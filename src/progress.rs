//! Progress bars for long offline jobs.

use indicatif::{ProgressBar, ProgressStyle};

/// A progress bar over `len` items with a message; hidden when stderr is not a terminal
/// unless `TERRAINMESH_PROGRESS=1`.
pub fn bar(len: usize, message: &str) -> ProgressBar {
    let pb = if std::io::IsTerminal::is_terminal(&std::io::stderr())
        || std::env::var_os("TERRAINMESH_PROGRESS").is_some()
    {
        ProgressBar::new(len as u64)
    } else {
        ProgressBar::hidden()
    };
    pb.set_style(
        ProgressStyle::with_template("{msg:>12} [{bar:40}] {pos}/{len} {per_sec} eta {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    pb.set_message(message.to_string());
    pb
}
