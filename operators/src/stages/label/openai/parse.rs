//! Parsing VLM replies: yes/no answers and the pointing formats of the models the paper uses
//! (see `shared/reference/peers.md` section 4). Pure functions; a reply that cannot be read is
//! an error naming what was expected, so a malformed server reply never becomes a label.

use serde::{Deserialize, Serialize};

/// How a pointing model writes its points.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PointFormat {
    /// Molmo: `<point x="61.5" y="40.6" alt="..">..</point>` or
    /// `<points x1=".." y1=".." x2=".." y2="..">`, percent of width and height.
    #[default]
    Molmo,
    /// Molmo2: `<points coords="frame pt x y pt x y ..">`, x and y on a 0-1000 scale.
    Molmo2,
    /// Qwen3-VL: JSON `{"point_2d": [x, y], ...}` (or a list of them, possibly in a ```json
    /// fence), 0-1000 relative coordinates.
    #[serde(rename = "qwen3-vl")]
    Qwen3Vl,
    /// A pointing wrapper service: JSON `{"points": [[x, y], ..]}` already in [0, 1].
    Json,
}

/// Reads a yes/no answer: the first word that is yes/no (any case, punctuation, markdown or a
/// "Answer:" prefix around it). `None` when the reply says neither or both first.
pub fn parse_yes_no(reply: &str) -> Option<bool> {
    for word in reply.split(|c: char| !c.is_alphanumeric()).filter(|w| !w.is_empty()) {
        match word.to_ascii_lowercase().as_str() {
            "yes" | "true" => return Some(true),
            "no" | "false" => return Some(false),
            _ => {}
        }
    }
    None
}

/// Reads the points of a reply as normalized `[x, y]`, clamped to [0, 1]. A reply that says
/// nothing was found (no point tags, an empty list) gives no points; a reply whose point
/// markup is broken is an error.
pub fn parse_points(reply: &str, format: PointFormat) -> Result<Vec<[f32; 2]>, String> {
    let points = match format {
        PointFormat::Molmo => molmo(reply)?,
        PointFormat::Molmo2 => molmo2(reply)?,
        PointFormat::Qwen3Vl => qwen(reply)?,
        PointFormat::Json => json_points(reply)?,
    };
    Ok(points.into_iter().map(|[x, y]| [x.clamp(0.0, 1.0) as f32, y.clamp(0.0, 1.0) as f32]).collect())
}

/// `name="value"` attributes of every `<tag ...>` opening in `text`.
fn tags<'a>(text: &'a str, tag: &str) -> Vec<Vec<(&'a str, &'a str)>> {
    let open = format!("<{tag}");
    let mut out = Vec::new();
    let mut rest = text;
    while let Some(at) = rest.find(&open) {
        let after = &rest[at + open.len()..];
        // `<point` must not match `<points`.
        if !after.starts_with(|c: char| c.is_whitespace() || c == '>' || c == '/') {
            rest = after;
            continue;
        }
        let end = after.find('>').unwrap_or(after.len());
        let mut attrs = Vec::new();
        let mut body = &after[..end];
        while let Some(eq) = body.find("=\"") {
            let name = body[..eq].rsplit(|c: char| c.is_whitespace()).next().unwrap_or("").trim();
            let value_start = eq + 2;
            let Some(len) = body[value_start..].find('"') else { break };
            attrs.push((name, &body[value_start..value_start + len]));
            body = &body[value_start + len + 1..];
        }
        out.push(attrs);
        rest = &after[end..];
    }
    out
}

fn number(value: &str, what: &str) -> Result<f64, String> {
    value.trim().parse::<f64>().ok().filter(|v| v.is_finite()).ok_or_else(|| format!("{what}: '{value}' is not a number"))
}

fn molmo(reply: &str) -> Result<Vec<[f64; 2]>, String> {
    let mut points = Vec::new();
    for attrs in tags(reply, "point") {
        let get = |k: &str| attrs.iter().find(|(n, _)| *n == k).map(|(_, v)| *v).ok_or_else(|| format!("Molmo <point> without {k}=\"..\""));
        points.push([number(get("x")?, "Molmo x")? / 100.0, number(get("y")?, "Molmo y")? / 100.0]);
    }
    for attrs in tags(reply, "points") {
        for i in 1.. {
            let (Some(x), Some(y)) = (attrs.iter().find(|(n, _)| *n == format!("x{i}")), attrs.iter().find(|(n, _)| *n == format!("y{i}"))) else { break };
            points.push([number(x.1, "Molmo x")? / 100.0, number(y.1, "Molmo y")? / 100.0]);
        }
    }
    Ok(points)
}

fn molmo2(reply: &str) -> Result<Vec<[f64; 2]>, String> {
    let mut points = Vec::new();
    for attrs in tags(reply, "points").into_iter().chain(tags(reply, "point")) {
        let Some((_, coords)) = attrs.iter().find(|(n, _)| *n == "coords") else { return Err("Molmo2 <points> without coords=\"..\"".into()) };
        // Groups `frame pt x y pt x y ...`, one per frame, separated by ';'.
        for group in coords.split(';').map(str::trim).filter(|g| !g.is_empty()) {
            let numbers: Vec<f64> = group.split_whitespace().map(|v| number(v, "Molmo2 coords")).collect::<Result<_, _>>()?;
            if numbers.len() < 4 || !(numbers.len() - 1).is_multiple_of(3) {
                return Err(format!("Molmo2 coords '{group}': expected 'frame (index x y)+'"));
            }
            points.extend(numbers[1..].chunks_exact(3).map(|c| [c[1] / 1000.0, c[2] / 1000.0]));
        }
    }
    Ok(points)
}

/// The JSON value in a reply: the whole reply, or the inside of a ``` fence, or from the first
/// `[` / `{` to the last matching bracket.
fn json_in(reply: &str) -> Result<serde_json::Value, String> {
    let mut text = reply.trim();
    if let Some(start) = text.find("```") {
        let inner = &text[start + 3..];
        let inner = inner.strip_prefix("json").unwrap_or(inner);
        text = inner.find("```").map_or(inner, |end| &inner[..end]).trim();
    }
    if let Ok(v) = serde_json::from_str(text) {
        return Ok(v);
    }
    let start = text.find(['[', '{']).ok_or_else(|| format!("no JSON in reply '{}'", preview(reply)))?;
    let end = text.rfind([']', '}']).filter(|&e| e > start).ok_or_else(|| format!("unterminated JSON in reply '{}'", preview(reply)))?;
    serde_json::from_str(&text[start..=end]).map_err(|e| format!("bad JSON in reply '{}': {e}", preview(reply)))
}

fn pair(v: &serde_json::Value, what: &str) -> Result<[f64; 2], String> {
    match v.as_array().map(Vec::as_slice) {
        Some([x, y, ..]) => {
            Ok([x.as_f64().ok_or_else(|| format!("{what}: x is not a number"))?, y.as_f64().ok_or_else(|| format!("{what}: y is not a number"))?])
        }
        _ => Err(format!("{what}: expected [x, y], found {v}")),
    }
}

fn qwen(reply: &str) -> Result<Vec<[f64; 2]>, String> {
    if !reply.contains("point_2d") && !reply.contains('[') {
        return Ok(Vec::new());
    }
    let value = json_in(reply)?;
    let items = match &value {
        serde_json::Value::Array(items) => items.clone(),
        other => vec![other.clone()],
    };
    items
        .iter()
        .map(|item| {
            let p = item.get("point_2d").ok_or_else(|| format!("Qwen3-VL item without point_2d: {item}"))?;
            pair(p, "Qwen3-VL point_2d").map(|[x, y]| [x / 1000.0, y / 1000.0])
        })
        .collect()
}

fn json_points(reply: &str) -> Result<Vec<[f64; 2]>, String> {
    let value = json_in(reply)?;
    let points = value.get("points").and_then(|p| p.as_array()).ok_or_else(|| format!("expected {{\"points\": [[x, y], ..]}}, found {}", preview(reply)))?;
    points.iter().map(|p| pair(p, "points")).collect()
}

/// The first 80 characters of a reply, for error messages.
pub fn preview(reply: &str) -> String {
    let mut s: String = reply.chars().take(80).collect();
    if reply.chars().count() > 80 {
        s.push_str("...");
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: &[[f32; 2]], b: &[[f32; 2]]) -> bool {
        a.len() == b.len() && a.iter().zip(b).all(|(p, q)| (p[0] - q[0]).abs() < 1e-6 && (p[1] - q[1]).abs() < 1e-6)
    }

    #[test]
    fn yes_no_is_tolerant() {
        for (reply, want) in [
            ("yes", Some(true)),
            ("No.", Some(false)),
            ("**Yes**", Some(true)),
            ("Answer: no", Some(false)),
            (" YES, the gripper is above", Some(true)),
            ("I cannot tell", None),
            ("", None),
            ("yesterday", None),
        ] {
            assert_eq!(parse_yes_no(reply), want, "{reply:?}");
        }
    }

    #[test]
    fn molmo_points() {
        let one = r#"<point x="61.5" y="40.6" alt="gray bowl">gray bowl</point>"#;
        assert!(close(&parse_points(one, PointFormat::Molmo).unwrap(), &[[0.615, 0.406]]));
        let many = r#"<points x1="10" y1="20" x2="30.5" y2="40" alt="cubes">cubes</points>"#;
        assert!(close(&parse_points(many, PointFormat::Molmo).unwrap(), &[[0.1, 0.2], [0.305, 0.4]]));
        assert!(parse_points("There is no bowl.", PointFormat::Molmo).unwrap().is_empty());
        assert!(parse_points(r#"<point x="abc" y="1">"#, PointFormat::Molmo).unwrap_err().contains("not a number"));
        assert!(parse_points(r#"<point y="1">"#, PointFormat::Molmo).unwrap_err().contains("x="));
    }

    #[test]
    fn molmo2_points() {
        let reply = r#"<points coords="1 1 534 361 2 612 380">yellow block</points>"#;
        assert!(close(&parse_points(reply, PointFormat::Molmo2).unwrap(), &[[0.534, 0.361], [0.612, 0.38]]));
        assert!(parse_points(r#"<points coords="1 1 534">x</points>"#, PointFormat::Molmo2).is_err());
    }

    #[test]
    fn qwen_points() {
        let fenced = "```json\n[{\"point_2d\": [500, 250], \"label\": \"gray bowl\"}, {\"point_2d\": [1000, 0], \"label\": \"b\"}]\n```";
        assert!(close(&parse_points(fenced, PointFormat::Qwen3Vl).unwrap(), &[[0.5, 0.25], [1.0, 0.0]]));
        let bare = r#"Sure: {"point_2d": [100, 900], "label": "cube"}"#;
        assert!(close(&parse_points(bare, PointFormat::Qwen3Vl).unwrap(), &[[0.1, 0.9]]));
        assert!(parse_points("No such object.", PointFormat::Qwen3Vl).unwrap().is_empty());
        assert!(parse_points(r#"[{"point_2d": "x"}]"#, PointFormat::Qwen3Vl).is_err());
        // Out-of-range coordinates are clamped into the frame.
        assert!(close(&parse_points(r#"{"point_2d": [1200, -5]}"#, PointFormat::Qwen3Vl).unwrap(), &[[1.0, 0.0]]));
    }

    #[test]
    fn json_points_from_a_wrapper() {
        assert!(close(&parse_points(r#"{"points": [[0.25, 0.5]]}"#, PointFormat::Json).unwrap(), &[[0.25, 0.5]]));
        assert!(parse_points(r#"{"points": []}"#, PointFormat::Json).unwrap().is_empty());
        assert!(parse_points("oops", PointFormat::Json).is_err());
    }
}
