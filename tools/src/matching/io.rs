//! Matching input and output: source points (grid or file), matches as CSV / JSON
//! (FORMAT.md §4), and matches as a sparse flow.

use std::io::{self, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::geometry::GeometryRecord;
use crate::atomic::write_atomic;
use crate::flow_io::Flow;

/// One correspondence: pixel `(x, y)` of A matches `(x2, y2)` of B.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Match {
    /// Source column in A.
    pub x: f32,
    /// Source row in A.
    pub y: f32,
    /// Target column in B (sub-pixel when refined).
    pub x2: f32,
    /// Target row in B (sub-pixel when refined).
    pub y2: f32,
    /// Inner product of the two descriptors at the integer match.
    pub score: f64,
}

/// How many matches remained after one stage of the pipeline.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct StageCount {
    /// The stage, e.g. `"forward-backward <= 3 px"`.
    pub stage: String,
    /// Matches left after it.
    pub remaining: usize,
}

/// What went wrong reading or writing points and matches.
#[derive(Debug, Error)]
pub enum MatchIoError {
    /// The grid step is zero.
    #[error("grid step must be at least 1")]
    GridStep,
    /// A points-file line is not two non-negative integers.
    #[error("points line {line}: expected two non-negative integers \"x y\", got \"{text}\"")]
    PointsLine {
        /// 1-based line number.
        line: usize,
        /// The line.
        text: String,
    },
    /// A point of the points file is outside the image.
    #[error("points line {line}: ({x}, {y}) is outside the {width}×{height} image")]
    PointOutside {
        /// 1-based line number.
        line: usize,
        /// Column.
        x: usize,
        /// Row.
        y: usize,
        /// Image width.
        width: usize,
        /// Image height.
        height: usize,
    },
    /// The CSV does not start with the header.
    #[error("matches CSV must start with the header {CSV_HEADER}")]
    CsvHeader,
    /// A CSV line is not 4 or 5 numbers.
    #[error("matches CSV line {line}: expected 4 or 5 numbers, got \"{text}\"")]
    CsvLine {
        /// 1-based line number.
        line: usize,
        /// The line.
        text: String,
    },
    /// A CSV coordinate is NaN, infinite or beyond the range of `f32`.
    #[error("matches CSV line {line}: coordinates must be finite (and within f32's range)")]
    CsvNotFinite {
        /// 1-based line number.
        line: usize,
    },
    /// A match's source is outside image A.
    #[error("match source ({x}, {y}) is outside the {width}×{height} image")]
    SourceOutside {
        /// Source column.
        x: f32,
        /// Source row.
        y: f32,
        /// Image width.
        width: usize,
        /// Image height.
        height: usize,
    },
    /// Two matches share a source pixel (a flow has one vector per pixel).
    #[error("two matches have the source pixel ({x}, {y})")]
    DuplicateSource {
        /// Column.
        x: usize,
        /// Row.
        y: usize,
    },
    /// The file could not be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: io::Error,
    },
    /// The JSON file is not a matches document.
    #[error("{}: not a matches JSON document: {source}", path.display())]
    Json {
        /// The file.
        path: PathBuf,
        /// The parser's error.
        source: serde_json::Error,
    },
    /// A matches file with an extension other than `.csv` / `.json`.
    #[error("{}: matches must be a .csv or .json file", path.display())]
    Extension {
        /// The file.
        path: PathBuf,
    },
    /// A JSON match's coordinate is beyond `f32`'s range (JSON has no NaN or infinity, but
    /// a finite number can overflow the `f32` a match stores).
    #[error("match {index} of the JSON document: coordinates must be within f32's range")]
    JsonNotFinite {
        /// 0-based index in `matches`.
        index: usize,
    },
    /// An error in the content of a file.
    #[error("{}: {source}", path.display())]
    InFile {
        /// The file.
        path: PathBuf,
        /// What is wrong inside it.
        source: Box<MatchIoError>,
    },
}

/// The source points of a regular grid with spacing `step`, centred in the image: on each
/// axis of length `n`, `o, o + step, …` with `o = ((n − 1) mod step) / 2` (integer division),
/// so the margins differ by at most one pixel and every image has at least one point.
///
/// # Errors
/// If `step` is 0.
pub fn grid_points(
    width: usize,
    height: usize,
    step: usize,
) -> Result<Vec<(usize, usize)>, MatchIoError> {
    if step == 0 {
        return Err(MatchIoError::GridStep);
    }
    let start = |n: usize| (n.saturating_sub(1) % step) / 2;
    let (x0, y0) = (start(width), start(height));
    Ok((y0..height)
        .step_by(step)
        .flat_map(|y| (x0..width).step_by(step).map(move |x| (x, y)))
        .collect())
}

/// Parses a points file: one `x y` or `x,y` pair of non-negative integers per line; blank lines
/// and lines starting with `#` are skipped.
///
/// # Errors
/// A malformed line or a point outside `width × height`, naming the line number.
pub fn parse_points(
    text: &str,
    width: usize,
    height: usize,
) -> Result<Vec<(usize, usize)>, MatchIoError> {
    let mut points = Vec::new();
    for (index, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let fields: Vec<&str> = line
            .split(|c: char| c == ',' || c.is_whitespace())
            .filter(|f| !f.is_empty())
            .collect();
        let parsed = match fields.as_slice() {
            [x, y] => x.parse::<usize>().ok().zip(y.parse::<usize>().ok()),
            _ => None,
        };
        let (x, y) = parsed.ok_or_else(|| MatchIoError::PointsLine {
            line: index + 1,
            text: line.to_string(),
        })?;
        if x >= width || y >= height {
            return Err(MatchIoError::PointOutside {
                line: index + 1,
                x,
                y,
                width,
                height,
            });
        }
        points.push((x, y));
    }
    Ok(points)
}

/// Reads a points file ([`parse_points`]).
///
/// # Errors
/// I/O errors and those of [`parse_points`], naming the file.
pub fn read_points(
    path: &Path,
    width: usize,
    height: usize,
) -> Result<Vec<(usize, usize)>, MatchIoError> {
    let text = std::fs::read_to_string(path).map_err(|source| MatchIoError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    parse_points(&text, width, height).map_err(|e| MatchIoError::InFile {
        path: path.to_path_buf(),
        source: Box::new(e),
    })
}

/// The matches as a sparse flow over a `width × height` image A: the vector `(x2 − x, y2 − y)`
/// at each match's (rounded) source pixel, invalid elsewhere.
///
/// # Errors
/// If a match's source is outside the image or two matches share a source pixel.
pub fn matches_to_flow(
    matches: &[Match],
    width: usize,
    height: usize,
) -> Result<Flow, MatchIoError> {
    let mut flow = Flow::new_invalid(width, height);
    for m in matches {
        let (x, y) = (m.x.round(), m.y.round());
        if !(x >= 0.0 && y >= 0.0 && (x as usize) < width && (y as usize) < height) {
            return Err(MatchIoError::SourceOutside {
                x: m.x,
                y: m.y,
                width,
                height,
            });
        }
        let (x, y) = (x as usize, y as usize);
        if flow.get(x, y).is_some() {
            return Err(MatchIoError::DuplicateSource { x, y });
        }
        flow.set(x, y, Some([m.x2 - m.x, m.y2 - m.y]));
    }
    Ok(flow)
}

/// The header line of the matches CSV.
pub const CSV_HEADER: &str = "x,y,x2,y2,score";

/// Writes matches as CSV (`x,y,x2,y2,score`, one match per line).
///
/// # Errors
/// I/O errors.
pub fn write_matches_csv(writer: &mut dyn Write, matches: &[Match]) -> io::Result<()> {
    writeln!(writer, "{CSV_HEADER}")?;
    for m in matches {
        writeln!(writer, "{},{},{},{},{}", m.x, m.y, m.x2, m.y2, m.score)?;
    }
    Ok(())
}

/// The JSON document written by `autoscaler match -o matches.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MatchesDocument {
    /// Width of image A.
    pub width: usize,
    /// Height of image A.
    pub height: usize,
    /// Counts after each stage.
    pub stages: Vec<StageCount>,
    /// The geometric model the matches were verified with (`--geometry`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub geometry: Option<GeometryRecord>,
    /// The matches.
    pub matches: Vec<Match>,
}

/// Parses matches from CSV text (header `x,y,x2,y2,score`; the score column is optional).
///
/// # Errors
/// A missing header or a malformed line, naming the line number.
pub fn parse_matches_csv(text: &str) -> Result<Vec<Match>, MatchIoError> {
    let mut lines = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty());
    match lines.next() {
        Some((_, header)) if header.trim().starts_with("x,y,x2,y2") => {}
        _ => return Err(MatchIoError::CsvHeader),
    }
    lines
        .map(|(index, line)| {
            let fields: Result<Vec<f64>, _> =
                line.split(',').map(|f| f.trim().parse::<f64>()).collect();
            let (x, y, x2, y2, score) = match fields.as_deref() {
                Ok([x, y, x2, y2]) => (*x, *y, *x2, *y2, f64::NAN),
                Ok([x, y, x2, y2, score]) => (*x, *y, *x2, *y2, *score),
                _ => {
                    return Err(MatchIoError::CsvLine {
                        line: index + 1,
                        text: line.to_string(),
                    })
                }
            };
            // Checked as stored: a finite f64 beyond f32's range would become infinite.
            let [x, y, x2, y2] = [x, y, x2, y2].map(|v| v as f32);
            if ![x, y, x2, y2].iter().all(|v| v.is_finite()) {
                return Err(MatchIoError::CsvNotFinite { line: index + 1 });
            }
            Ok(Match {
                x,
                y,
                x2,
                y2,
                score,
            })
        })
        .collect()
}

fn extension(path: &Path) -> Option<String> {
    path.extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase)
}

/// Parses a `.json` matches document read from `path` (named in the errors).
///
/// # Errors
/// Text that is not a matches document, or a coordinate beyond `f32`'s range.
pub fn parse_matches_json(text: &str, path: &Path) -> Result<MatchesDocument, MatchIoError> {
    let document: MatchesDocument =
        serde_json::from_str(text).map_err(|source| MatchIoError::Json {
            path: path.to_path_buf(),
            source,
        })?;
    if let Some(index) = document
        .matches
        .iter()
        .position(|m| ![m.x, m.y, m.x2, m.y2].iter().all(|v| v.is_finite()))
    {
        return Err(MatchIoError::InFile {
            path: path.to_path_buf(),
            source: Box::new(MatchIoError::JsonNotFinite { index }),
        });
    }
    Ok(document)
}

/// Reads a `.json` matches document, or a `.csv` as a document without stages (width and
/// height 0: unknown).
///
/// # Errors
/// I/O errors, unknown extensions, malformed content, naming the file.
pub fn read_matches_document(path: &Path) -> Result<MatchesDocument, MatchIoError> {
    let kind = extension(path);
    if !matches!(kind.as_deref(), Some("csv" | "json")) {
        return Err(MatchIoError::Extension {
            path: path.to_path_buf(),
        });
    }
    let text = std::fs::read_to_string(path).map_err(|source| MatchIoError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    if kind.as_deref() == Some("json") {
        return parse_matches_json(&text, path);
    }
    let matches = parse_matches_csv(&text).map_err(|e| MatchIoError::InFile {
        path: path.to_path_buf(),
        source: Box::new(e),
    })?;
    Ok(MatchesDocument {
        width: 0,
        height: 0,
        stages: Vec::new(),
        geometry: None,
        matches,
    })
}

/// Reads matches from a `.csv` or `.json` file written by `autoscaler match`.
///
/// # Errors
/// I/O errors, unknown extensions, malformed content.
pub fn read_matches(path: &Path) -> Result<Vec<Match>, MatchIoError> {
    read_matches_document(path).map(|doc| doc.matches)
}

/// Writes matches to `path` atomically, as CSV or JSON according to its extension.
///
/// # Errors
/// An extension other than `.csv`/`.json`, or I/O errors.
pub fn write_matches(path: &Path, document: &MatchesDocument) -> Result<(), MatchIoError> {
    let result = match extension(path).as_deref() {
        Some("csv") => write_atomic(path, |w| write_matches_csv(w, &document.matches)),
        Some("json") => write_atomic(path, |w| {
            serde_json::to_writer_pretty(&mut *w, document).map_err(io::Error::other)?;
            writeln!(w)
        }),
        _ => {
            return Err(MatchIoError::Extension {
                path: path.to_path_buf(),
            })
        }
    };
    result.map_err(|source| MatchIoError::Io {
        path: path.to_path_buf(),
        source,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grid_and_points() {
        // 5 wide, step 3: o = (4 mod 3) / 2 = 0 → 0, 3; 4 high: o = (3 mod 3) / 2 = 0 → 0, 3.
        assert_eq!(
            grid_points(5, 4, 3).unwrap(),
            vec![(0, 0), (3, 0), (0, 3), (3, 3)]
        );
        // 8 wide, step 4: o = (7 mod 4) / 2 = 1 → 1, 5 (margins 1 and 2).
        assert_eq!(grid_points(8, 1, 4).unwrap(), vec![(1, 0), (5, 0)]);
        assert_eq!(grid_points(1, 1, 8).unwrap(), vec![(0, 0)]);
        assert_eq!(grid_points(2, 1, 1).unwrap(), vec![(0, 0), (1, 0)]);
        assert!(matches!(grid_points(2, 2, 0), Err(MatchIoError::GridStep)));
        let points = parse_points("# header\n1 2\n\n3,0\n", 4, 4).unwrap();
        assert_eq!(points, vec![(1, 2), (3, 0)]);
        assert!(matches!(
            parse_points("1 2 3\n", 4, 4),
            Err(MatchIoError::PointsLine { line: 1, .. })
        ));
        assert!(parse_points("1.5 2\n", 4, 4).is_err());
        assert!(matches!(
            parse_points("\n4 0\n", 4, 4),
            Err(MatchIoError::PointOutside {
                line: 2,
                x: 4,
                y: 0,
                ..
            })
        ));
    }

    #[test]
    fn matches_csv_round_trip_and_flow() {
        let matches = vec![
            Match {
                x: 1.0,
                y: 0.0,
                x2: 3.5,
                y2: -0.25,
                score: 12.0,
            },
            Match {
                x: 0.0,
                y: 1.0,
                x2: 0.0,
                y2: 1.0,
                score: -3.0,
            },
        ];
        let mut bytes = Vec::new();
        write_matches_csv(&mut bytes, &matches).unwrap();
        let text = String::from_utf8(bytes).unwrap();
        assert_eq!(text, "x,y,x2,y2,score\n1,0,3.5,-0.25,12\n0,1,0,1,-3\n");
        assert_eq!(parse_matches_csv(&text).unwrap(), matches);
        let flow = matches_to_flow(&matches, 2, 2).unwrap();
        assert_eq!(flow.get(1, 0), Some([2.5, -0.25]));
        assert_eq!(flow.get(0, 1), Some([0.0, 0.0]));
        assert_eq!(flow.valid_count(), 2);
        assert!(matches!(
            matches_to_flow(&[matches[0], matches[0]], 2, 2),
            Err(MatchIoError::DuplicateSource { x: 1, y: 0 })
        ));
        assert!(matches_to_flow(&matches, 1, 1).is_err());
        assert!(matches!(
            parse_matches_csv("a,b\n"),
            Err(MatchIoError::CsvHeader)
        ));
        assert!(matches!(
            parse_matches_csv("x,y,x2,y2,score\n1,2,3\n"),
            Err(MatchIoError::CsvLine { line: 2, .. })
        ));
        assert!(matches!(
            parse_matches_csv("x,y,x2,y2\n1,2,3,inf\n"),
            Err(MatchIoError::CsvNotFinite { line: 2 })
        ));
        // Finite as f64, infinite as the f32 a match stores (found by fuzz/fuzz_targets/text_files.rs).
        let json = r#"{"width":4,"height":4,"stages":[],"matches":[{"x":1,"y":1e48,"x2":3,"y2":4,"score":1}]}"#;
        assert!(matches!(
            parse_matches_json(json, Path::new("m.json")),
            Err(MatchIoError::InFile { source, .. }) if matches!(*source, MatchIoError::JsonNotFinite { index: 0 })
        ));
        assert!(matches!(
            parse_matches_csv("x,y,x2,y2\n1,1e48,3,4\n"),
            Err(MatchIoError::CsvNotFinite { line: 2 })
        ));
    }

    #[test]
    fn file_errors_name_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let bad = dir.path().join("bad.csv");
        std::fs::write(&bad, "x,y,x2,y2\n1,2\n").unwrap();
        let message = read_matches(&bad).unwrap_err().to_string();
        assert!(
            message.contains("bad.csv") && message.contains("line 2"),
            "{message}"
        );
        let txt = dir.path().join("m.txt");
        assert!(matches!(
            read_matches(&txt),
            Err(MatchIoError::Extension { .. })
        ));
        let json = dir.path().join("m.json");
        std::fs::write(&json, "{}").unwrap();
        assert!(read_matches(&json)
            .unwrap_err()
            .to_string()
            .contains("not a matches JSON"));
    }
}
