//! The `preflab` binary: parse arguments, start logging, hand over to [`preflab::cli::run`].

fn main() -> std::process::ExitCode {
    preflab::cli::main()
}
