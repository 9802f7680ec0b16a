//! Why a request got an error reply instead of actions. Every failure of one request is a
//! [`RequestError`]; its `Display` text is what the client receives in the text frame (which
//! openpi-client raises as `RuntimeError`), so the messages are part of the protocol.

use crate::msgpack::DecodeError;

/// How an error reply for non-finite actions begins (counted apart in `/metrics`).
pub const NON_FINITE_ACTIONS: &str = "the policy produced non-finite actions";

/// One request's failure, as the client is told it.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RequestError {
    // The frame.
    #[error("requests must be binary msgpack frames, got a text frame")]
    TextFrame,
    #[error(
        "request frame is {len} bytes, larger than the server's limit of {max} bytes \
         (--max-frame-mb)"
    )]
    FrameTooLarge { len: usize, max: usize },
    #[error("malformed request: {0}")]
    Malformed(#[from] DecodeError),
    #[error(
        "server busy: {max_queued} requests already wait for the model \
         (--max-queued-requests); retry"
    )]
    Busy { max_queued: usize },

    // The observation.
    #[error("a request must be a map (an observation), got {0}")]
    NotAMap(&'static str),
    #[error("missing key {0:?}")]
    MissingKey(String),
    #[error("missing key {0:?} (the server has no --default-prompt)")]
    MissingPrompt(String),
    /// A depth key the geometry expert needs; `what` says what to send.
    #[error("missing key {key:?} (this model's geometry expert reads depth: send {what})")]
    MissingDepth { key: String, what: &'static str },
    /// An entry of the wrong type, dtype or shape: `key: expected X[, got Y]`.
    #[error("{key}: expected {expected}{}", got.as_deref().map(|g| format!(", got {g}")).unwrap_or_default())]
    Expected {
        key: String,
        expected: String,
        got: Option<String>,
    },
    #[error("{0}: contains NaN or infinite values")]
    NonFinite(String),
    #[error("{key}: intrinsics need finite values and positive focal lengths, got {values:?}")]
    BadIntrinsics { key: String, values: Vec<f64> },

    /// A hand-built [`crate::server::RobotProfile`] whose image maps to no camera slot
    /// (`RobotProfile::load` refuses these).
    #[error("robot profile {profile}: {key} maps to unknown slot {slot:?}")]
    UnknownSlot {
        profile: String,
        key: String,
        slot: String,
    },
    /// A hand-built profile whose depth keys belong to an image it does not have.
    #[error(
        "robot profile {profile}: depth {depth:?} belongs to image {image:?}, which is not one \
         of its images"
    )]
    DepthWithoutImage {
        profile: String,
        depth: String,
        image: String,
    },

    // The policy.
    /// Preprocessing or the model refused the request or failed (the message is theirs).
    #[error("{0}")]
    Policy(String),
    /// Never sent to the arm (issue 13): the client raises on the error frame instead.
    #[error(
        "{NON_FINITE_ACTIONS}: {count} of {total} values, first {first} at [step {step}, dim \
         {dim}]; no actions sent (check the checkpoint's weights and action statistics)"
    )]
    NonFiniteActions {
        count: usize,
        total: usize,
        first: f32,
        step: usize,
        dim: usize,
    },

    /// A fault of the server, not of the request.
    #[error("internal error: {0}")]
    Internal(String),
}

impl RequestError {
    /// `key: expected X, got Y`.
    pub(crate) fn expected(key: &str, expected: impl Into<String>, got: impl Into<String>) -> Self {
        RequestError::Expected {
            key: key.to_string(),
            expected: expected.into(),
            got: Some(got.into()),
        }
    }

    /// A failure of preprocessing or the model, by its message.
    pub(crate) fn policy(e: impl std::fmt::Display) -> Self {
        RequestError::Policy(e.to_string())
    }
}

#[cfg(test)]
mod tests {
    use super::RequestError as E;
    use crate::msgpack::{DecodeError, DecodeErrorKind};

    /// The texts clients see, as the server wrote them before the enum existed.
    #[test]
    fn messages_are_the_protocols() {
        let s = |key: &str| key.to_string();
        let cases = [
            (
                E::TextFrame,
                "requests must be binary msgpack frames, got a text frame",
            ),
            (
                E::FrameTooLarge { len: 20, max: 10 },
                "request frame is 20 bytes, larger than the server's limit of 10 bytes \
                 (--max-frame-mb)",
            ),
            (
                E::Malformed(DecodeError {
                    path: "$".into(),
                    offset: 0,
                    kind: DecodeErrorKind::ReservedMarker,
                }),
                "malformed request: $: reserved msgpack byte 0xc1 (at byte 0)",
            ),
            (
                E::Busy { max_queued: 3 },
                "server busy: 3 requests already wait for the model (--max-queued-requests); \
                 retry",
            ),
            (
                E::NotAMap("int"),
                "a request must be a map (an observation), got int",
            ),
            (E::MissingKey(s("state")), "missing key \"state\""),
            (
                E::MissingPrompt(s("prompt")),
                "missing key \"prompt\" (the server has no --default-prompt)",
            ),
            (
                E::MissingDepth {
                    key: s("d"),
                    what: "a float [H, W] depth map in metres",
                },
                "missing key \"d\" (this model's geometry expert reads depth: send a float \
                 [H, W] depth map in metres)",
            ),
            (
                E::expected(
                    "observation/image",
                    "a uint8 [H, W, 3] array",
                    "<f4 [2, 2, 3]",
                ),
                "observation/image: expected a uint8 [H, W, 3] array, got <f4 [2, 2, 3]",
            ),
            (
                E::Expected {
                    key: s("prompt"),
                    expected: s("a string"),
                    got: None,
                },
                "prompt: expected a string",
            ),
            (
                E::NonFinite(s("state")),
                "state: contains NaN or infinite values",
            ),
            (
                E::BadIntrinsics {
                    key: s("k"),
                    values: vec![0.0, 1.5],
                },
                "k: intrinsics need finite values and positive focal lengths, got [0.0, 1.5]",
            ),
            (
                E::UnknownSlot {
                    profile: s("p"),
                    key: s("cam"),
                    slot: s("x"),
                },
                "robot profile p: cam maps to unknown slot \"x\"",
            ),
            (
                E::DepthWithoutImage {
                    profile: s("p"),
                    depth: s("d"),
                    image: s("i"),
                },
                "robot profile p: depth \"d\" belongs to image \"i\", which is not one of its \
                 images",
            ),
            (E::Policy(s("state has 40 dims")), "state has 40 dims"),
            (
                E::NonFiniteActions {
                    count: 2,
                    total: 70,
                    first: f32::NAN,
                    step: 1,
                    dim: 3,
                },
                "the policy produced non-finite actions: 2 of 70 values, first NaN at [step 1, \
                 dim 3]; no actions sent (check the checkpoint's weights and action statistics)",
            ),
            (
                E::Internal(s("the inference thread stopped")),
                "internal error: the inference thread stopped",
            ),
        ];
        for (e, text) in cases {
            assert_eq!(e.to_string(), text);
        }
    }
}
