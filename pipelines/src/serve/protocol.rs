//! The policy server's protocol: HTTP/1.1 with JSON bodies, images inline as base64, so that a
//! Python client needs nothing but the standard library (`examples/policy_client.py`).
//!
//! | request | body | reply |
//! |---|---|---|
//! | `POST /v1/sessions` | [`OpenRequest`] (every field optional) | 201, [`SessionInfo`] |
//! | `POST /v1/sessions/{id}/step` | [`StepRequest`] | 200, [`StepReply`] |
//! | `DELETE /v1/sessions/{id}` | none | 204 |
//! | `GET /v1/health` | none | 200, [`Health`] |
//!
//! A step request carries the state of step `t` (steps in order from 0), the frames of the
//! cameras the session lists in `cameras` (`{"rgb": base64, "width", "height"}` of raw 8-bit
//! RGB rows, or `{"png": base64}`), and `event`, the answer to the task's event question, on
//! the steps a Keyframe policy's labeler samples (`needs_event`). The reply is the action to
//! take now; `replanned` says that a new chunk was sampled at this step. A step sent again
//! (the same `t`, say after a lost reply) gets the same reply, and changes nothing. Every error is a
//! 4xx (the request) or 5xx (the server) with `{"error": "one line"}`.
//!
//! Decoding is pure (bytes in, a request or a one-line reason out), so it is fuzzed as such.

use std::collections::BTreeMap;

use base64::Engine;
use serde::{Deserialize, Serialize};
use wksp_operators::learn::policy::session::Sensors;
use wksp_operators::vision::RgbImage;

/// The largest request body accepted, bytes.
pub const MAX_BODY_BYTES: usize = 16 << 20;
/// The largest frame side accepted, pixels.
pub const MAX_FRAME_SIDE: usize = 2048;
/// The most frames one step may carry.
pub const MAX_FRAMES: usize = 4;

/// `POST /v1/sessions`: what seeds the session's noise (and a Keyframe policy's in-loop
/// labeler), as `wksp eval` seeds rollout `episode` of an evaluation seeded with `seed`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OpenRequest {
    /// The run's seed.
    pub seed: u64,
    /// The episode index.
    pub episode: i64,
}

/// The reply to `POST /v1/sessions`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SessionInfo {
    /// The session's id, for its step and close requests.
    pub session: String,
    /// The policy's method.
    pub method: String,
    /// Width of `state`.
    pub state_dim: usize,
    /// Width of each action.
    pub action_dim: usize,
    /// Actions executed per chunk.
    pub action_horizon: usize,
    /// Image columns each step must carry a frame of.
    pub cameras: Vec<String>,
    /// Whether steps must carry `event` (on the labeler's sampled steps).
    pub needs_event: bool,
    /// A Keyframe labeler's sample rate (0 when `needs_event` is false).
    pub event_every: usize,
}

/// One camera frame, raw RGB or PNG, base64.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged, deny_unknown_fields)]
pub enum Frame {
    /// Raw 8-bit RGB rows, `height * width * 3` bytes.
    Rgb {
        /// The pixels, base64.
        rgb: String,
        /// Width.
        width: usize,
        /// Height.
        height: usize,
    },
    /// A PNG file, base64.
    Png {
        /// The file, base64.
        png: String,
    },
}

/// `POST /v1/sessions/{id}/step`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StepRequest {
    /// The step, counted from 0.
    pub t: usize,
    /// `observation.state` at step t.
    pub state: Vec<f32>,
    /// The event answer at step t (Keyframe policies, on sampled steps).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub event: Option<bool>,
    /// Frames by image column.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub frames: BTreeMap<String, Frame>,
}

/// The reply to a step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepReply {
    /// The action to take at step t.
    pub action: Vec<f32>,
    /// Whether a chunk was sampled at this step.
    pub replanned: bool,
}

/// The reply to `GET /v1/health`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Health {
    /// The policy's method.
    pub method: String,
    /// Sessions open.
    pub sessions: usize,
}

/// A decoded step: the request with its frames as images.
#[derive(Debug)]
pub struct Observation {
    /// The step.
    pub t: usize,
    /// The state.
    pub state: Vec<f32>,
    /// The event answer.
    pub event: Option<bool>,
    /// Frames by column.
    pub frames: BTreeMap<String, RgbImage>,
}

impl Sensors for Observation {
    fn frame(&self, column: &str) -> Option<RgbImage> {
        self.frames.get(column).cloned()
    }
    fn event(&self) -> Option<bool> {
        self.event
    }
}

/// Decodes an open request (an empty body is all defaults).
pub fn decode_open(body: &[u8]) -> Result<OpenRequest, String> {
    if body.iter().all(u8::is_ascii_whitespace) {
        return Ok(OpenRequest::default());
    }
    serde_json::from_slice(body).map_err(|e| format!("not an open request: {e}"))
}

/// Decodes a step request: JSON, a finite state, at most [`MAX_FRAMES`] frames of at most
/// [`MAX_FRAME_SIDE`] a side (PNG headers checked before decoding).
pub fn decode_step(body: &[u8]) -> Result<Observation, String> {
    let request: StepRequest = serde_json::from_slice(body).map_err(|e| format!("not a step request: {e}"))?;
    if let Some(i) = request.state.iter().position(|v| !v.is_finite()) {
        return Err(format!("state[{i}] is not finite"));
    }
    if request.frames.len() > MAX_FRAMES {
        return Err(format!("{} frames; at most {MAX_FRAMES} cameras per step", request.frames.len()));
    }
    let frames = request.frames.iter().map(|(column, frame)| Ok((column.clone(), decode_frame(column, frame)?))).collect::<Result<_, String>>()?;
    Ok(Observation { t: request.t, state: request.state, event: request.event, frames })
}

fn decode_frame(column: &str, frame: &Frame) -> Result<RgbImage, String> {
    let b64 = |text: &str| base64::engine::general_purpose::STANDARD.decode(text).map_err(|e| format!("frames.{column}: not base64: {e}"));
    match frame {
        Frame::Rgb { rgb, width, height } => {
            if *width == 0 || *height == 0 || *width > MAX_FRAME_SIDE || *height > MAX_FRAME_SIDE {
                return Err(format!("frames.{column}: a {width}x{height} frame; sides must be 1..={MAX_FRAME_SIDE}"));
            }
            let pixels = b64(rgb)?;
            if pixels.len() != width * height * 3 {
                return Err(format!("frames.{column}: {} bytes for a {width}x{height} RGB frame ({} expected)", pixels.len(), width * height * 3));
            }
            Ok(RgbImage { pixels, width: *width, height: *height })
        }
        Frame::Png { png } => {
            let bytes = b64(png)?;
            // The header's size checked before the decoder allocates for it.
            if let Some((width, height)) = png_size(&bytes)
                && (width == 0 || height == 0 || width > MAX_FRAME_SIDE || height > MAX_FRAME_SIDE)
            {
                return Err(format!("frames.{column}: a {width}x{height} PNG; sides must be 1..={MAX_FRAME_SIDE}"));
            }
            RgbImage::from_png(&bytes, &format!("frames.{column}")).map_err(|e| e.to_string())
        }
    }
}

/// The width and height a PNG's IHDR chunk declares.
fn png_size(bytes: &[u8]) -> Option<(usize, usize)> {
    let be = |at: usize| bytes.get(at..at + 4).map(|b| u32::from_be_bytes([b[0], b[1], b[2], b[3]]) as usize);
    (bytes.get(12..16) == Some(b"IHDR")).then_some(())?;
    Some((be(16)?, be(20)?))
}

/// A frame as the client sends it: raw RGB, base64.
pub fn encode_frame(image: &RgbImage) -> Frame {
    Frame::Rgb { rgb: base64::engine::general_purpose::STANDARD.encode(&image.pixels), width: image.width, height: image.height }
}
