//! The `ivmp` binary: see `ivmp --help`.
fn main() -> anyhow::Result<()> {
    ivmp::cli::main()
}
