//! Fuzzing the policy server's request decoder (`serve::protocol`): valid step and open
//! requests mutated (bytes replaced, cut short, pieces glued) and random bytes decode to a
//! request or a one-line reason, never a panic; what decodes is what a session may take (a
//! finite state, frames of the declared size).
//!
//! Cases per property: 2048, or `WKSP_PROPTEST_CASES`.

use base64::Engine;
use proptest::prelude::*;
use wksp_operators::sim::camera::encode_png;
use wksp_operators::vision::RgbImage;
use wksp_pipelines::serve::protocol::{Frame, StepRequest, decode_open, decode_step, encode_frame};

fn cases() -> ProptestConfig {
    let cases = std::env::var("WKSP_PROPTEST_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(2048);
    ProptestConfig { cases, failure_persistence: None, ..ProptestConfig::default() }
}

/// A valid step request with a raw frame and a PNG frame.
fn valid_step() -> Vec<u8> {
    let image = RgbImage { pixels: (0..4 * 3 * 3).map(|i| i as u8).collect(), width: 4, height: 3 };
    let png = encode_png(&[7u8; 12], 2, 2);
    let mut frames = std::collections::BTreeMap::new();
    frames.insert("observation.images.global".to_string(), encode_frame(&image));
    frames.insert("observation.images.wrist".to_string(), Frame::Png { png: base64::engine::general_purpose::STANDARD.encode(&png) });
    serde_json::to_vec(&StepRequest { t: 3, state: vec![0.5, -1.0, 2.0], event: Some(true), frames }).unwrap()
}

/// Pieces of requests that a mutation glues in: numbers at the edges, wrong types, other keys.
const PIECES: &[&str] = &[
    "\"t\":",
    "18446744073709551616",
    "-1",
    "1e400",
    "NaN",
    "null",
    "\"state\":",
    "[1e39]",
    "[]",
    "\"frames\":",
    "{\"rgb\":\"AAAA\",\"width\":1,\"height\":1}",
    "{\"rgb\":\"\",\"width\":100000,\"height\":100000}",
    "{\"png\":\"iVBORw0KGgo=\"}",
    "\"event\":",
    "true",
    "\"seed\":",
    "\"episode\":",
    "{",
    "}",
    "[",
    "]",
    ",",
    "\"",
];

fn check(body: &[u8]) {
    if let Ok(o) = decode_step(body) {
        assert!(o.state.iter().all(|v| v.is_finite()), "a decoded state is finite");
        for image in o.frames.values() {
            assert_eq!(image.pixels.len(), image.width * image.height * 3, "a decoded frame has its declared size");
        }
    }
    if let Err(reason) = decode_step(body) {
        assert!(!reason.is_empty(), "a refusal says why");
    }
    let _ = decode_open(body);
}

proptest! {
    #![proptest_config(cases())]

    #[test]
    fn mutated_step_requests_decode_or_are_refused(edits in prop::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 0..12), cut in any::<prop::sample::Index>(), cut_it in any::<bool>()) {
        let mut body = valid_step();
        for (at, byte) in edits {
            let i = at.index(body.len());
            body[i] = byte;
        }
        if cut_it {
            let n = cut.index(body.len() + 1);
            body.truncate(n);
        }
        check(&body);
    }

    #[test]
    fn glued_pieces_decode_or_are_refused(pieces in prop::collection::vec(prop::sample::select(PIECES), 0..24)) {
        let body: String = pieces.concat();
        check(body.as_bytes());
        check(format!("{{{body}}}").as_bytes());
    }

    #[test]
    fn random_bytes_decode_or_are_refused(body in prop::collection::vec(any::<u8>(), 0..512)) {
        check(&body);
    }
}

#[test]
fn the_valid_request_decodes_with_both_frame_forms() {
    let o = decode_step(&valid_step()).unwrap();
    assert_eq!((o.t, o.state.as_slice(), o.event), (3, &[0.5, -1.0, 2.0][..], Some(true)));
    assert_eq!(o.frames["observation.images.global"].pixels, (0..36).map(|i| i as u8).collect::<Vec<_>>());
    assert_eq!(o.frames["observation.images.wrist"].pixels, vec![7u8; 12]);
    assert!(
        decode_step(br#"{"t": 0, "state": [1.0], "frames": {"c": {"rgb": "AAAA", "width": 2, "height": 2}}}"#)
            .unwrap_err()
            .contains("3 bytes for a 2x2 RGB frame")
    );
    assert!(decode_step(br#"{"t": 0, "state": [1.0], "velocity": 2}"#).unwrap_err().contains("velocity"));
    assert_eq!(decode_open(b"").unwrap(), Default::default());
    // A PNG whose header declares 100000 x 100000 is refused before the decoder allocates.
    let mut png = encode_png(&[0u8; 12], 2, 2);
    png[16..20].copy_from_slice(&100_000u32.to_be_bytes());
    png[20..24].copy_from_slice(&100_000u32.to_be_bytes());
    let body = format!(r#"{{"t": 0, "state": [1.0], "frames": {{"c": {{"png": "{}"}}}}}}"#, base64::engine::general_purpose::STANDARD.encode(&png));
    assert!(decode_step(body.as_bytes()).unwrap_err().contains("a 100000x100000 PNG"));
}
