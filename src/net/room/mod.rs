//! Calls through a Media over QUIC relay (`moq-relay`): every participant connects outward
//! to the relay, so two people behind home NATs can talk, and up to four share a room. Each
//! publishes one broadcast (`<room>/<participant>`) with its setup, video, audio and control
//! tracks and subscribes to everyone else's; the relay fans them out and keeps the latest
//! setup for whoever joins later. What it forwards is sealed end to end with keys from the
//! room code (`seal`), which the relay never sees.
//!
//! `code` and `seal` are the room's secret and its keys, `state` the protocol on a fake
//! clock, `link` the MoQ shell, `call` the threads and loops of one participant, `relay`
//! the relay itself.

pub mod call;
pub mod code;
pub mod keys;
pub mod link;
pub mod path;
pub mod relay;
pub mod seal;
pub mod state;

pub use code::RoomCode;
