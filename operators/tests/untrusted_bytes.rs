//! Property tests of the parsers that read bytes from outside: VLM replies (yes/no and every
//! point format), PNG frames and `info.json`. Each gets random and mutated inputs and must
//! answer with a value or an error, never a panic; what it accepts must be well formed.
//!
//! Cases per property: 512, or `WKSP_PROPTEST_CASES` (the note gives a longer run's figure).

use proptest::prelude::*;
use wksp_operators::dataset::DatasetInfo;
use wksp_operators::sim::camera::{decode_png, encode_png};
use wksp_operators::stages::label::openai::parse::{PointFormat, parse_points, parse_yes_no};

fn cases() -> ProptestConfig {
    let cases = std::env::var("WKSP_PROPTEST_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(512);
    ProptestConfig { cases, failure_persistence: None, ..ProptestConfig::default() }
}

/// Pieces of real replies, glued in any order: what a confused model writes, which reaches far
/// deeper into a parser than uniform noise.
fn reply() -> impl Strategy<Value = String> {
    let piece = prop_oneof![
        Just("<point x=\"".to_string()),
        Just("\" y=\"".to_string()),
        Just("\" alt=\"cube\">cube</point>".to_string()),
        Just("<points x1=\"".to_string()),
        Just("\" x2=\"".to_string()),
        Just("\" y1=\"".to_string()),
        Just("<points coords=\"1 1 ".to_string()),
        Just("{\"point_2d\": [".to_string()),
        Just("], \"label\": \"cube\"}".to_string()),
        Just("```json\n[".to_string()),
        Just("]\n```".to_string()),
        Just("{\"points\": [[".to_string()),
        Just(", ".to_string()),
        Just("Yes".to_string()),
        Just("no.".to_string()),
        any::<f64>().prop_map(|v| v.to_string()),
        any::<i64>().prop_map(|v| v.to_string()),
        Just("NaN".to_string()),
        Just("1e400".to_string()),
        Just("-0".to_string()),
        "\\PC{0,12}",
    ];
    prop::collection::vec(piece, 0..24).prop_map(|parts| parts.concat())
}

fn format() -> impl Strategy<Value = PointFormat> {
    prop_oneof![Just(PointFormat::Molmo), Just(PointFormat::Molmo2), Just(PointFormat::Qwen3Vl), Just(PointFormat::Json)]
}

/// A valid PNG of a small frame with some of its bytes replaced, cut short or extended.
fn mutated_png() -> impl Strategy<Value = Vec<u8>> {
    (1usize..12, 1usize..12, any::<u8>(), prop::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 0..6), any::<prop::sample::Index>(), any::<bool>())
        .prop_map(|(w, h, fill, edits, cut, truncate)| {
            let mut png = encode_png(&vec![fill; w * h * 3], w, h);
            for (at, byte) in edits {
                let i = at.index(png.len());
                png[i] = byte;
            }
            if truncate {
                png.truncate(cut.index(png.len() + 1));
            }
            png
        })
}

proptest! {
    #![proptest_config(cases())]

    #[test]
    fn yes_no_replies_never_panic(text in prop_oneof![reply(), "\\PC*"]) {
        let _ = parse_yes_no(&text);
    }

    #[test]
    fn point_replies_never_panic_and_accepted_points_are_finite(text in prop_oneof![reply(), "\\PC*"], format in format()) {
        if let Ok(points) = parse_points(&text, format) {
            prop_assert!(points.iter().flatten().all(|v| v.is_finite()), "{text:?} -> {points:?}");
        }
    }

    #[test]
    fn png_frames_never_panic_and_a_decoded_frame_has_its_size(bytes in prop_oneof![mutated_png(), prop::collection::vec(any::<u8>(), 0..256)]) {
        if let Ok((rgb, width, height)) = decode_png(&bytes, "property test") {
            prop_assert_eq!(rgb.len(), width * height * 3);
        }
    }

    #[test]
    fn info_json_never_panics(text in prop_oneof![
        "\\PC*",
        reply(),
        Just(r#"{"codebase_version": "v3.0", "total_episodes": -1}"#.to_string()),
        (any::<i64>(), any::<u32>()).prop_map(|(n, fps)| format!(r#"{{"codebase_version": "v3.0", "robot_type": null, "total_episodes": {n}, "total_frames": {n}, "total_tasks": 1, "chunks_size": 1000, "data_files_size_in_mb": 100, "video_files_size_in_mb": 500, "fps": {fps}, "splits": {{}}, "data_path": "x", "video_path": null, "features": {{}}}}"#)),
    ]) {
        if let Ok(info) = serde_json::from_str::<DatasetInfo>(&text) {
            let _ = info.arrow_schema(std::path::Path::new("info.json"));
            let _ = info.fingerprint();
        }
    }
}
