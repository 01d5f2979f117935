//! The binary's clap code beyond `main.rs` (not part of the library): the `data` and
//! `follower` subcommands.

pub mod data;
pub mod follower;

/// `println!` that returns the write's error instead of panicking: a closed stdout
/// (`flexvln … | head`) ends the command quietly with exit code 141 (see `main`).
macro_rules! outln {
    ($($t:tt)*) => {{
        use std::io::Write as _;
        writeln!(std::io::stdout().lock(), $($t)*)
    }};
}

/// `print!` that returns the write's error (see [`outln`]).
macro_rules! out {
    ($($t:tt)*) => {{
        use std::io::Write as _;
        write!(std::io::stdout().lock(), $($t)*)
    }};
}

pub(crate) use {out, outln};

/// Whether `e` (or what caused it) is a write to a closed pipe.
pub fn is_broken_pipe(e: &anyhow::Error) -> bool {
    e.chain().any(|c| {
        c.downcast_ref::<std::io::Error>()
            .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
    })
}
