//! Video features: camera frames stored as MP4 files in LeRobot v3's layout, decoded and
//! encoded through FFmpeg's libraries (`ffmpeg-next`).
//!
//! A `dtype: video` feature keeps no column in the data files. Its frames live in
//! `videos/<camera>/chunk-XXX/file-XXX.mp4` (the `video_path` template of `info.json`), and
//! the episodes table says where each episode's frames are: `videos/<camera>/chunk_index`,
//! `file_index`, `from_timestamp` and `to_timestamp`. Frame f of an episode is the decoded
//! frame nearest to `from_timestamp + timestamp[f]`, within LeRobot's tolerance
//! ([`TIMESTAMP_TOLERANCE_S`]); a frame farther than that is an error, never a guess.
//!
//! Decoding goes once per episode, in order: one seek to the keyframe at or before the
//! episode's start, then forward until its end. [`encode_mp4`] writes H.264 in yuv420p with
//! a keyframe every [`KEYFRAME_INTERVAL`] frames (see their docs for why H.264 and why 10).

use std::path::Path;
use std::sync::Once;

use ffmpeg::format::Pixel;
use ffmpeg::software::scaling;
use ffmpeg::util::frame::video::Video;
use ffmpeg_next as ffmpeg;

use crate::core::error::{Error, Location, Result};
use crate::vision::RgbImage;

/// How far a decoded frame's time may be from the time asked for, s (LeRobot's
/// `LeRobotDataset(tolerance_s=1e-4)`).
pub const TIMESTAMP_TOLERANCE_S: f64 = 1e-4;
/// Frames between keyframes in the videos wksp writes. LeRobot encodes with `g=2`, so that a
/// random frame decodes after at most one other; wksp reads episodes in order, and at 10 a
/// random frame costs at most 9 more small decodes while CubeDrop's 64x64 camera takes half
/// the bytes of `g=2` (measured in the README's video section).
pub const KEYFRAME_INTERVAL: u32 = 10;
/// x264's constant rate factor in the videos wksp writes: on CubeDrop's 64x64 camera, 28 puts
/// a frame within about 3 of 255 levels of its PNG (mean absolute error) at a twentieth of its
/// bytes (LeRobot's AV1 default is CRF 30; the README's video section has the measurements).
pub const CRF: u32 = 28;
/// The codec wksp writes, as `info.json`'s `video.codec` names it.
pub const CODEC: &str = "h264";
/// The pixel format wksp writes.
pub const PIXEL_FORMAT: &str = "yuv420p";

fn init() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // Initialization only registers codecs; it fails on no supported build.
        let _ = ffmpeg::init();
        ffmpeg::util::log::set_level(ffmpeg::util::log::Level::Error);
    });
}

/// The frames of `path` nearest to each of `times` (seconds, increasing), each within
/// [`TIMESTAMP_TOLERANCE_S`]; `at` names the camera and episode in errors.
pub fn decode_frames(path: &Path, times: &[f64], at: &Location) -> Result<Vec<RgbImage>> {
    init();
    let fail = |what: String| Error::data(at.clone(), format!("{}: {what}", path.display()));
    if !path.is_file() {
        return Err(fail("the video file does not exist".into()));
    }
    if let Some(f) = (0..times.len()).find(|&f| !times[f].is_finite() || (f > 0 && times[f] < times[f - 1])) {
        return Err(Error::data(at.clone().frame(f as i64), format!("{}: frame time {} s is not finite or goes back in time", path.display(), times[f])));
    }
    let (Some(&first), Some(&last)) = (times.first(), times.last()) else { return Ok(Vec::new()) };
    // Seek a second early: the container indexes keyframes by decode time, and with B-frames a
    // keyframe's display time may lie after frames that follow it in the file. Should the seek
    // still land after the first frame wanted, decode from the start.
    let mut decoded = decode_window(path, (first - 1.0).max(0.0), first, last, &fail)?;
    if first > 1.0 && decoded.iter().map(|d| d.0).fold(f64::INFINITY, f64::min) > first + TIMESTAMP_TOLERANCE_S {
        decoded = decode_window(path, 0.0, first, last, &fail)?;
    }
    // Presentation order, whatever order the frames came out in.
    decoded.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut out = Vec::with_capacity(times.len());
    let mut next = 0;
    for (f, &t) in times.iter().enumerate() {
        // Both are increasing: advance to the decoded frame nearest to t.
        while next + 1 < decoded.len() && (decoded[next + 1].0 - t).abs() <= (decoded[next].0 - t).abs() {
            next += 1;
        }
        match decoded.get(next) {
            Some((found, image)) if (found - t).abs() <= TIMESTAMP_TOLERANCE_S => out.push(image.clone()),
            Some((found, _)) => {
                return Err(Error::data(
                    at.clone().frame(f as i64),
                    format!(
                        "{}: no frame at {t:.6} s (the nearest is at {found:.6} s, farther than the tolerance of {TIMESTAMP_TOLERANCE_S} s): the video is shorter than the episode or its timestamps differ",
                        path.display()
                    ),
                ));
            }
            None => return Err(Error::data(at.clone().frame(f as i64), format!("{}: no frames from {first:.6} s on", path.display()))),
        }
    }
    Ok(out)
}

/// The frames of `path` shown from `first` to `last` seconds (within the tolerance), with their
/// times, decoded after a seek to the keyframe at or before `start` seconds.
fn decode_window(path: &Path, start: f64, first: f64, last: f64, fail: &dyn Fn(String) -> Error) -> Result<Vec<(f64, RgbImage)>> {
    let mut input = ffmpeg::format::input(path).map_err(|e| fail(format!("not a readable video: {e}")))?;
    let stream = input.streams().best(ffmpeg::media::Type::Video).ok_or_else(|| fail("holds no video stream".into()))?;
    let (index, time_base) = (stream.index(), f64::from(stream.time_base()));
    let context = ffmpeg::codec::context::Context::from_parameters(stream.parameters()).map_err(|e| fail(format!("codec parameters: {e}")))?;
    let mut decoder = context.decoder().video().map_err(|e| fail(format!("no decoder for its codec: {e}")))?;
    // AV_TIME_BASE units (microseconds); the range makes it the keyframe at or before.
    let start = (start * 1e6) as i64;
    if start > 0 {
        input.seek(start, ..start).map_err(|e| fail(format!("seeking to {first} s: {e}")))?;
    }
    let mut decoded: Vec<(f64, RgbImage)> = Vec::new();
    let mut scaler: Option<scaling::Context> = None;
    let mut frame = Video::empty();
    let mut take = |decoder: &mut ffmpeg::decoder::Video, decoded: &mut Vec<(f64, RgbImage)>| -> Result<bool> {
        while decoder.receive_frame(&mut frame).is_ok() {
            let Some(pts) = frame.timestamp().or(frame.pts()) else { continue };
            let t = pts as f64 * time_base;
            if t < first - TIMESTAMP_TOLERANCE_S {
                continue;
            }
            if t > last + TIMESTAMP_TOLERANCE_S {
                return Ok(true);
            }
            let (w, h) = (frame.width(), frame.height());
            let scaler = match &mut scaler {
                Some(s) => s,
                None => scaler.insert(
                    scaling::Context::get(frame.format(), w, h, Pixel::RGB24, w, h, scaling::Flags::BILINEAR)
                        .map_err(|e| fail(format!("no conversion of {:?} to RGB: {e}", frame.format())))?,
                ),
            };
            let mut rgb = Video::empty();
            scaler.run(&frame, &mut rgb).map_err(|e| fail(format!("converting a frame to RGB: {e}")))?;
            decoded.push((t, packed_rgb(&rgb)));
        }
        Ok(false)
    };
    let mut done = false;
    for (s, packet) in input.packets() {
        if s.index() != index {
            continue;
        }
        decoder.send_packet(&packet).map_err(|e| fail(format!("decoding: {e}")))?;
        if take(&mut decoder, &mut decoded)? {
            done = true;
            break;
        }
    }
    if !done {
        decoder.send_eof().map_err(|e| fail(format!("decoding: {e}")))?;
        take(&mut decoder, &mut decoded)?;
    }
    Ok(decoded)
}

/// A packed `[height, width, 3]` copy of an RGB24 frame (FFmpeg pads its rows).
fn packed_rgb(frame: &Video) -> RgbImage {
    let (width, height, stride) = (frame.width() as usize, frame.height() as usize, frame.stride(0));
    let data = frame.data(0);
    let mut pixels = Vec::with_capacity(width * height * 3);
    for row in 0..height {
        pixels.extend_from_slice(&data[row * stride..row * stride + width * 3]);
    }
    RgbImage { pixels, width, height }
}

/// Writes `frames` (one size, even sides) as an MP4 at `fps` to `path`: H.264 (libx264, CRF
/// [`CRF`], preset `medium`, one thread) in yuv420p, a keyframe every [`KEYFRAME_INTERVAL`] frames,
/// frame i at time i / fps; `at` names the camera and episode in errors. The file is synced
/// to disk before this returns.
///
/// H.264 rather than LeRobot's default AV1: every decoder reads it (LeRobot's PyAV and
/// torchcodec, browsers, video players), and x264 encodes any even size where SVT-AV1 needs
/// frames of at least 64 pixels a side.
pub fn encode_mp4(path: &Path, frames: &[RgbImage], fps: u32, at: &Location) -> Result<()> {
    init();
    let fail = |what: String| Error::data(at.clone(), format!("{}: {what}", path.display()));
    let Some(first) = frames.first() else { return Err(fail("no frames to encode".into())) };
    let (width, height) = (first.width, first.height);
    if width % 2 == 1 || height % 2 == 1 || width == 0 || height == 0 {
        return Err(fail(format!("{width}x{height} frames: H.264 in yuv420p needs even sides")));
    }
    if let Some((i, f)) = frames.iter().enumerate().find(|(_, f)| (f.width, f.height) != (width, height) || f.pixels.len() != width * height * 3) {
        return Err(fail(format!("frame {i} is {}x{}, frame 0 {width}x{height}", f.width, f.height)));
    }
    let codec = ffmpeg::encoder::find_by_name("libx264").ok_or_else(|| fail("this FFmpeg has no libx264 encoder".into()))?;
    let mut output = ffmpeg::format::output_as(path, "mp4").map_err(|e| fail(format!("opening for writing: {e}")))?;
    let global_header = output.format().flags().contains(ffmpeg::format::Flags::GLOBAL_HEADER);
    let mut stream = output.add_stream(codec).map_err(|e| fail(format!("adding a stream: {e}")))?;
    let time_base = ffmpeg::Rational::new(1, fps as i32);
    let mut encoder = ffmpeg::codec::context::Context::new_with_codec(codec).encoder().video().map_err(|e| fail(format!("encoder: {e}")))?;
    encoder.set_width(width as u32);
    encoder.set_height(height as u32);
    encoder.set_format(Pixel::YUV420P);
    encoder.set_time_base(time_base);
    encoder.set_frame_rate(Some(ffmpeg::Rational::new(fps as i32, 1)));
    encoder.set_gop(KEYFRAME_INTERVAL);
    encoder.set_max_b_frames(0);
    if global_header {
        encoder.set_flags(ffmpeg::codec::Flags::GLOBAL_HEADER);
    }
    let mut options = ffmpeg::Dictionary::new();
    options.set("crf", &CRF.to_string());
    options.set("preset", "medium");
    // One thread: episodes are encoded in parallel by the dataflow's workers, and x264's own
    // threads would compete with them (2 workers on 2 cores ran 2.7 times slower).
    options.set("threads", "1");
    let mut encoder = encoder.open_with(options).map_err(|e| fail(format!("opening libx264: {e}")))?;
    stream.set_parameters(&encoder);
    stream.set_time_base(time_base);
    output.write_header().map_err(|e| fail(format!("writing the header: {e}")))?;
    let stream_time_base = output.stream(0).map(|s| s.time_base()).unwrap_or(time_base);
    let mut scaler = scaling::Context::get(Pixel::RGB24, width as u32, height as u32, Pixel::YUV420P, width as u32, height as u32, scaling::Flags::BILINEAR)
        .map_err(|e| fail(format!("no RGB to yuv420p conversion: {e}")))?;
    let drain = |encoder: &mut ffmpeg::encoder::Video, output: &mut ffmpeg::format::context::Output| -> Result<()> {
        let mut packet = ffmpeg::Packet::empty();
        while encoder.receive_packet(&mut packet).is_ok() {
            packet.set_stream(0);
            // Every frame lasts 1/fps: without a duration the muxer's edit list ends the
            // stream at the last frame's start and players (and decoders) drop it.
            packet.set_duration(1);
            packet.rescale_ts(time_base, stream_time_base);
            packet.write_interleaved(output).map_err(|e| fail(format!("writing a packet: {e}")))?;
        }
        Ok(())
    };
    for (i, image) in frames.iter().enumerate() {
        let mut rgb = Video::new(Pixel::RGB24, width as u32, height as u32);
        let stride = rgb.stride(0);
        for row in 0..height {
            rgb.data_mut(0)[row * stride..row * stride + width * 3].copy_from_slice(&image.pixels[row * width * 3..(row + 1) * width * 3]);
        }
        let mut yuv = Video::empty();
        scaler.run(&rgb, &mut yuv).map_err(|e| fail(format!("converting frame {i}: {e}")))?;
        yuv.set_pts(Some(i as i64));
        encoder.send_frame(&yuv).map_err(|e| fail(format!("encoding frame {i}: {e}")))?;
        drain(&mut encoder, &mut output)?;
    }
    encoder.send_eof().map_err(|e| fail(format!("flushing the encoder: {e}")))?;
    drain(&mut encoder, &mut output)?;
    output.write_trailer().map_err(|e| fail(format!("writing the trailer: {e}")))?;
    drop(output);
    std::fs::File::open(path).and_then(|f| f.sync_all()).map_err(|e| Error::io(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(i: usize, w: usize, h: usize) -> RgbImage {
        // A bright square moving one pixel a frame over a dark background.
        let mut pixels = vec![20u8; w * h * 3];
        for y in 4..12 {
            for x in (i + 2)..(i + 10) {
                pixels[(y * w + x) * 3..(y * w + x) * 3 + 3].copy_from_slice(&[230, 200, 40]);
            }
        }
        RgbImage { pixels, width: w, height: h }
    }

    #[test]
    fn encoded_frames_decode_at_their_times_close_to_the_originals() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("v.mp4");
        let frames: Vec<RgbImage> = (0..12).map(|i| frame(i, 32, 24)).collect();
        encode_mp4(&path, &frames, 10, &Location::default()).unwrap();
        // A later part alone (a seek), and the whole.
        let at = Location::default().column("observation.images.global").episode(3);
        let part = decode_frames(&path, &[0.5, 0.6, 0.7], &at).unwrap();
        let all = decode_frames(&path, &(0..12).map(|i| i as f64 / 10.0).collect::<Vec<_>>(), &at).unwrap();
        assert_eq!(all.len(), 12);
        assert_eq!(part, all[5..8].to_vec(), "a seek decodes the same frames");
        for (i, (got, want)) in all.iter().zip(&frames).enumerate() {
            assert_eq!((got.width, got.height), (32, 24));
            let err = got.pixels.iter().zip(&want.pixels).map(|(&a, &b)| (a as f64 - b as f64).abs()).sum::<f64>() / want.pixels.len() as f64;
            assert!(err < 8.0, "frame {i}: mean absolute error {err} of 255");
        }
        // Past the end: an error naming the file, the camera, the episode and the frame.
        let err = decode_frames(&path, &[1.1, 1.2, 1.3], &at).unwrap_err().to_string();
        assert!(err.contains("v.mp4") && err.contains("observation.images.global") && err.contains("episode 3") && err.contains("frame 1"), "{err}");
        let err = decode_frames(&dir.path().join("none.mp4"), &[0.0], &at).unwrap_err().to_string();
        assert!(err.contains("does not exist") && err.contains("episode 3"), "{err}");
        std::fs::write(dir.path().join("bad.mp4"), b"not a video").unwrap();
        let err = decode_frames(&dir.path().join("bad.mp4"), &[0.0], &at).unwrap_err().to_string();
        assert!(err.contains("not a readable video"), "{err}");
        assert!(encode_mp4(&dir.path().join("odd.mp4"), &[frame(0, 31, 24)], 10, &at).unwrap_err().to_string().contains("even"));
        // Frame times that go back, or are not numbers, are refused before decoding.
        let err = decode_frames(&path, &[0.2, 0.1], &at).unwrap_err().to_string();
        assert!(err.contains("frame 1") && err.contains("back in time"), "{err}");
        assert!(decode_frames(&path, &[f64::NAN], &at).is_err());
    }
}
