//! Serving support for strata policies over openpi's policy-server protocol.
//!
//! openpi's websocket policy server (`src/openpi/serving/websocket_policy_server.py`) and its
//! client (`packages/openpi-client/src/openpi_client/websocket_client_policy.py`) exchange
//! msgpack messages in which numpy arrays are tagged maps; [`msgpack`] is a Rust codec for
//! exactly that format, hardened for untrusted input; [`server`] is `strata serve`, the
//! openpi-compatible websocket server around a StrataVLA checkpoint, and [`error`] what a request
//! that fails tells its client; [`checkpoint`] reads what a strata, openpi or lerobot checkpoint
//! folder holds besides the weights; [`oft`] serves OpenVLA-OFT folders through the same protocol.

pub mod checkpoint;
pub mod episode;
pub mod error;
pub mod inference;
pub mod limits;
mod metrics;
pub mod msgpack;
pub mod oft;
pub mod profile;
pub mod server;
mod session;
pub mod transport;
