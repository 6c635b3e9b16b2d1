//! The `ivmp` binary: see `ivmp --help`.
#![allow(clippy::unwrap_used, clippy::expect_used)]
fn main() -> anyhow::Result<()> {
    ivmp::cli::main()
}
