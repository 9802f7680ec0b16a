//! `strata eval …`: LIBERO in the loop.
//!
//! - `strata eval libero` starts `strata serve` (this same binary) on a free port, runs the
//!   Python LIBERO client (`tools/libero/eval_libero.py`, openpi's LIBERO protocol; compiled into
//!   this binary) against it, prints the suite table and always stops the server, also on errors
//!   and Ctrl-C.
//! - `strata eval cache-stats` replays frames recorded with `--record` through the real
//!   geometry cache (dHash keys, LRU, and with a checkpoint the full StrataVLA step, so router
//!   skips are real) and prints hits / writes / skips / peak entries per episode and overall.
//!
//! One file per command: [`libero`], [`cache_stats`], [`venv`] (`strata eval libero-venv`);
//! `strata eval open-loop` is `crate::open_loop`.

use clap::Subcommand;

mod cache_stats;
mod libero;
mod venv;

#[derive(Subcommand)]
pub enum EvalCommand {
    /// Evaluate a checkpoint in the LIBERO simulator (openpi's LIBERO protocol, or lerobot's):
    /// serves it with `strata serve`, runs the Python LIBERO client against it and prints the
    /// suite table.
    ///
    /// Needs the LIBERO venv: `strata eval libero-venv DIR` (or, in a checkout,
    /// `tools/libero/make_venv.sh target/libero-venv`) and `apt-get install -y libosmesa6`.
    Libero(libero::LiberoArgs),
    /// Replay frames recorded by `strata eval libero --record DIR` through the geometry cache
    /// and print hits / writes / router skips / peak entries per episode and overall.
    ///
    /// With --checkpoint every frame pair runs the checkpoint's full StrataVLA step (router,
    /// dHash cache, VGGT on misses), so skips and hits are the policy's own; without it only the
    /// dHash keys and the LRU cache run and every step counts as geometry-active.
    CacheStats(cache_stats::CacheStatsArgs),
    /// Compare a checkpoint's action chunks with a LeRobot dataset's recorded ones, frame by
    /// frame, through the serving path (the frames sent as the LIBERO client sends them), and
    /// print the mean absolute error per action dim.
    OpenLoop(crate::open_loop::OpenLoopArgs),
    /// Make the Python venv `strata eval libero` needs (LIBERO, MuJoCo 2.3.7, openpi-client;
    /// PyPI, ~2 GB) with the pinned tools/libero/make_venv.sh compiled into this binary, then
    /// pass `--python DIR/bin/python` or set STRATA_LIBERO_PYTHON.
    LiberoVenv(venv::VenvArgs),
}

pub fn run(cmd: EvalCommand) -> anyhow::Result<()> {
    match cmd {
        EvalCommand::Libero(a) => libero::run(a),
        EvalCommand::CacheStats(a) => cache_stats::run(a),
        EvalCommand::OpenLoop(a) => crate::open_loop::run(a),
        EvalCommand::LiberoVenv(a) => venv::run(a),
    }
}
