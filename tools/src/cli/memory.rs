//! The memory limit of `--max-memory`: a request whose estimated peak exceeds it is refused
//! before any work, so nothing is written and the machine is not driven into swap.

use super::CliError;

/// Bytes the limit defaults to where `/proc/meminfo` cannot be read.
pub const FALLBACK_LIMIT: u64 = 4 << 30;

/// Parses a size: bytes, or a number with a suffix K, M, G, T (powers of 1024; `KiB`, `MB`,
/// … are read the same), e.g. `8G`, `1.5G`, `512M`.
///
/// # Errors
/// A message naming the text when it is not such a size or is zero.
pub fn parse_size(text: &str) -> Result<u64, String> {
    let trimmed = text.trim();
    let split = trimmed
        .find(|c: char| !(c.is_ascii_digit() || c == '.'))
        .unwrap_or(trimmed.len());
    let (number, suffix) = trimmed.split_at(split);
    let shift = match suffix.trim().to_ascii_uppercase().as_str() {
        "" | "B" => 0,
        "K" | "KB" | "KIB" => 10,
        "M" | "MB" | "MIB" => 20,
        "G" | "GB" | "GIB" => 30,
        "T" | "TB" | "TIB" => 40,
        _ => return Err(format!("{text:?} is not a size (e.g. 8G, 512M, 1000000)")),
    };
    let value: f64 = number
        .parse()
        .map_err(|_| format!("{text:?} is not a size (e.g. 8G, 512M, 1000000)"))?;
    let bytes = value * (1u64 << shift) as f64;
    if !(bytes >= 1.0 && bytes < u64::MAX as f64) {
        return Err(format!("{text:?} is not a positive size"));
    }
    Ok(bytes as u64)
}

/// The default limit: the memory the kernel reports available now (`MemAvailable` of
/// `/proc/meminfo`: free memory plus what the page cache can give back), else
/// [`FALLBACK_LIMIT`].
pub fn default_limit() -> u64 {
    std::fs::read_to_string("/proc/meminfo")
        .ok()
        .and_then(|text| meminfo_field(&text, "MemAvailable"))
        .unwrap_or(FALLBACK_LIMIT)
}

fn meminfo_field(text: &str, name: &str) -> Option<u64> {
    let line = text.lines().find(|l| l.split(':').next() == Some(name))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    kib.checked_mul(1024)
}

/// `bytes` for people: `3.1 GiB`, `512.0 MiB`.
pub fn human(bytes: u64) -> String {
    let units = ["B", "KiB", "MiB", "GiB", "TiB"];
    let mut value = bytes as f64;
    let mut unit = 0;
    while value >= 1024.0 && unit + 1 < units.len() {
        value /= 1024.0;
        unit += 1;
    }
    if unit == 0 {
        format!("{bytes} B")
    } else {
        format!("{value:.1} {}", units[unit])
    }
}

/// Refuses `what` when its `estimate` exceeds `limit` (`None`: [`default_limit`]).
///
/// # Errors
/// A one-line message with the estimate, the limit and `hint`.
pub fn check(estimate: u64, limit: Option<u64>, what: &str, hint: &str) -> Result<(), CliError> {
    let (limit, source) = match limit {
        Some(limit) => (limit, "--max-memory"),
        None => (
            default_limit(),
            "the memory available; --max-memory to change",
        ),
    };
    if estimate > limit {
        return Err(CliError(format!(
            "{what} would need about {} of memory, more than the limit of {} ({source}); \
             nothing done{hint}",
            human(estimate),
            human(limit)
        )));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_parse_with_binary_suffixes() {
        assert_eq!(parse_size("1000"), Ok(1000));
        assert_eq!(parse_size("8G"), Ok(8 << 30));
        assert_eq!(parse_size("1.5g"), Ok(3 << 29));
        assert_eq!(parse_size("512MiB"), Ok(512 << 20));
        assert_eq!(parse_size(" 2 KB "), Ok(2048));
        for bad in ["", "G", "-1G", "0", "1.2.3M", "5Q", "nan"] {
            assert!(parse_size(bad).is_err(), "{bad:?}");
        }
    }

    #[test]
    fn meminfo_is_read_in_kib() {
        let text = "MemTotal:       24000000 kB\nMemAvailable:   20000000 kB\n";
        assert_eq!(meminfo_field(text, "MemAvailable"), Some(20_000_000 * 1024));
        assert_eq!(meminfo_field(text, "MemFree"), None);
        assert!(default_limit() > 0);
    }

    #[test]
    fn refusal_names_estimate_and_limit() {
        let e = check(3 << 30, Some(1 << 30), "this match", "").unwrap_err();
        assert_eq!(
            e.0,
            "this match would need about 3.0 GiB of memory, more than the limit of 1.0 GiB \
             (--max-memory); nothing done"
        );
        assert!(check(1 << 30, Some(1 << 30), "x", "").is_ok());
        assert_eq!(human(1536), "1.5 KiB");
    }
}
