//! The `preflab` binary: parse arguments, start logging, hand over to [`preflab::cli::run`].

/// mimalloc instead of glibc's malloc: training allocates and frees tensors of hundreds of KB
/// every op, which glibc serves with fresh mmaps (page faults and zeroing took a sixth of a
/// small DTR step, perf); mimalloc keeps and reuses them (0.235 s → about 0.18 s a step).
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> std::process::ExitCode {
    preflab::cli::main()
}
