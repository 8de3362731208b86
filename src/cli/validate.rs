//! Checks on command-line values, shared by every subcommand. Contract: a bad
//! value gives one error line naming the flag, the value and the allowed
//! range; NaN fails every range check; thread and job counts are capped at
//! [`MAX_THREADS`] and time steps at [`MAX_STEPS`].

use anyhow::bail;

/// Most worker threads (or parallel frames) a command starts.
pub const MAX_THREADS: usize = 256;
/// Most time steps T a frame may run (the memory estimate bounds it too).
pub const MAX_STEPS: usize = 1000;

/// `--threads`/`--jobs`: 1 to [`MAX_THREADS`]; default the available cores.
pub fn threads(flag: &str, v: Option<usize>) -> anyhow::Result<usize> {
    match v {
        None => Ok(std::thread::available_parallelism()
            .map_or(1, |n| n.get())
            .min(MAX_THREADS)),
        Some(n) if (1..=MAX_THREADS).contains(&n) => Ok(n),
        Some(n) => bail!("{flag} {n}: must be 1 to {MAX_THREADS}"),
    }
}

/// `--steps`: 1 to [`MAX_STEPS`].
pub fn steps(flag: &str, v: usize) -> anyhow::Result<usize> {
    if !(1..=MAX_STEPS).contains(&v) {
        bail!("{flag} {v}: must be 1 to {MAX_STEPS}");
    }
    Ok(v)
}

/// A finite number in `[lo, hi]`.
pub fn in_range(flag: &str, v: f64, lo: f64, hi: f64) -> anyhow::Result<f64> {
    if !(v >= lo && v <= hi) {
        bail!("{flag} {v}: must be a number in [{lo}, {hi}]");
    }
    Ok(v)
}

/// A finite number > 0.
pub fn positive(flag: &str, v: f64) -> anyhow::Result<f64> {
    if !(v.is_finite() && v > 0.0) {
        bail!("{flag} {v}: must be a finite number > 0");
    }
    Ok(v)
}

/// A finite number >= 0.
pub fn non_negative(flag: &str, v: f64) -> anyhow::Result<f64> {
    if !(v.is_finite() && v >= 0.0) {
        bail!("{flag} {v}: must be a finite number >= 0");
    }
    Ok(v)
}

/// `--ratio`: in (0, 1] when given.
pub fn ratio(flag: &str, v: Option<f64>) -> anyhow::Result<Option<f64>> {
    if let Some(r) = v {
        if !(r > 0.0 && r <= 1.0) {
            bail!("{flag} {r}: must be in (0, 1]");
        }
    }
    Ok(v)
}

/// A byte count such as `8G`, `512M`, `1.5GiB` or `1000000` (clap value
/// parser of `--max-memory`; K, M, G, T are powers of 1024).
pub fn parse_bytes(s: &str) -> Result<u64, String> {
    let t = s.trim();
    let split = t
        .find(|c: char| !(c.is_ascii_digit() || c == '.'))
        .unwrap_or(t.len());
    let (num, unit) = t.split_at(split);
    let v: f64 = num
        .parse()
        .map_err(|_| format!("`{s}` is not a size (e.g. 8G, 512M, 1000000)"))?;
    let mult = match unit.trim().to_ascii_uppercase().as_str() {
        "" | "B" => 1u64,
        "K" | "KB" | "KIB" => 1 << 10,
        "M" | "MB" | "MIB" => 1 << 20,
        "G" | "GB" | "GIB" => 1 << 30,
        "T" | "TB" | "TIB" => 1 << 40,
        u => return Err(format!("`{s}`: unknown unit `{u}` (use K, M, G or T)")),
    };
    let bytes = v * mult as f64;
    if !(bytes.is_finite() && bytes >= 1.0 && bytes < u64::MAX as f64) {
        return Err(format!("`{s}` is not a usable size"));
    }
    Ok(bytes as u64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_parse_with_binary_units() {
        assert_eq!(parse_bytes("1000"), Ok(1000));
        assert_eq!(parse_bytes("8G"), Ok(8 << 30));
        assert_eq!(parse_bytes("1.5 GiB"), Ok(3 << 29));
        assert_eq!(parse_bytes("512m"), Ok(512 << 20));
        assert!(parse_bytes("nan").is_err());
        assert!(parse_bytes("0").is_err());
        assert!(parse_bytes("5X").is_err());
    }

    #[test]
    fn nan_and_out_of_range_values_fail_with_the_flag() {
        let e = in_range("--min-score", f64::NAN, 0.0, 1.0).unwrap_err();
        assert!(e.to_string().contains("--min-score"));
        assert!(positive("--sharpness", 0.0).is_err());
        assert!(non_negative("--weight-decay", f64::NAN).is_err());
        assert!(threads("--threads", Some(100_000)).is_err());
        assert!(threads("--threads", Some(0)).is_err());
        assert_eq!(threads("--threads", Some(3)).unwrap(), 3);
        assert!(steps("--steps", 1_000_000).is_err());
        assert!(ratio("--ratio", Some(f64::NAN)).is_err());
    }
}
