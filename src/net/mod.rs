//! The call's network side, in the quinn manner: plain state machines (media datagrams and
//! their reassembly, the jitter buffer, rate control, pairing, the control messages, the
//! simulated bad network) that tests drive on a fake clock, and a thin quinn shell
//! (`link`, `socket`) with the call's tasks (`call`) around them.

pub mod call;
pub mod call_state;
pub mod control;
pub mod headless;
pub mod impair;
pub mod jitter;
pub mod link;
pub mod media;
pub mod pairing;
pub mod rate;
pub mod receiver;
pub mod report;
pub mod room;
pub mod sender;
pub mod socket;
#[cfg(test)]
pub(crate) mod testing;
pub mod voice_link;
pub mod voice_wire;
pub mod watch;
