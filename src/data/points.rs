//! Radar point clouds as K-Radar stores them (`sprdr_*.npy`).
//!
//! Format contract: a 2-D `.npy` array of N rows by 4 columns
//! `[x, y, z, pw]` (or 5 columns `[x, y, z, pw, doppler]`), metres in the
//! radar frame, power already divided by 1e13. Dtype `f4` or `f8` (either
//! byte order), C or Fortran order. In memory the rows are kept row-major
//! as `f32`. Every value must be finite. Written files are `<f4`, C order.

use std::path::Path;

use npyz::{DType, NpyFile, Order, TypeChar, WriterBuilder};

use crate::error::{Error, Result};

/// A point cloud: `cols` (4 or 5) values per point, row-major.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Points {
    /// 4 (`x, y, z, pw`) or 5 (`x, y, z, pw, doppler`).
    pub cols: usize,
    /// Row-major N x `cols` values.
    pub data: Vec<f32>,
}

impl Points {
    /// An empty cloud with `cols` columns.
    pub fn empty(cols: usize) -> Self {
        Points {
            cols,
            data: Vec::new(),
        }
    }

    /// Number of points.
    pub fn len(&self) -> usize {
        // A zero-column cloud (never valid on disk) counts as empty.
        self.data.len().checked_div(self.cols).unwrap_or(0)
    }

    /// True when the cloud holds no point.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The `i`-th point's values (panics if `i >= len()`, like slice indexing).
    pub fn row(&self, i: usize) -> &[f32] {
        &self.data[i * self.cols..(i + 1) * self.cols]
    }

    /// Iterates over the rows.
    pub fn rows(&self) -> impl Iterator<Item = &[f32]> {
        self.data.chunks_exact(self.cols.max(1))
    }

    /// Checks the column count, the data length and that every value is finite.
    /// `at` names the source in the error.
    pub fn validate(&self, at: &Path) -> Result<()> {
        if self.cols != 4 && self.cols != 5 {
            return Err(Error::format(
                at,
                format!("expected 4 or 5 columns, got {}", self.cols),
            ));
        }
        if !self.data.len().is_multiple_of(self.cols) {
            return Err(Error::format(
                at,
                format!(
                    "{} values do not make whole rows of {}",
                    self.data.len(),
                    self.cols
                ),
            ));
        }
        for (i, r) in self.rows().enumerate() {
            if let Some(c) = r.iter().position(|v| !v.is_finite()) {
                return Err(Error::format(
                    at,
                    format!("row {i} column {c} is not finite ({})", r[c]),
                ));
            }
        }
        Ok(())
    }
}

/// Reads a K-Radar points file (see the module docs for the accepted forms).
pub fn read_points(path: &Path) -> Result<Points> {
    parse_points(&crate::io::read_regular(path)?, path)
}

/// Parses the bytes of a points file; `path` names it in errors.
pub fn parse_points(bytes: &[u8], path: &Path) -> Result<Points> {
    let npy = NpyFile::new(bytes)
        .map_err(|e| Error::format(path, format!("not a readable .npy file: {e}")))?;
    let shape = npy.shape().to_vec();
    if shape.len() != 2 {
        return Err(Error::format(
            path,
            format!("expected a 2-D array (N x 4 or N x 5), got shape {shape:?}"),
        ));
    }
    let (n, cols) = (shape[0] as usize, shape[1] as usize);
    if cols != 4 && cols != 5 {
        return Err(Error::format(
            path,
            format!("expected 4 or 5 columns, got shape {shape:?}"),
        ));
    }
    let order = npy.order();
    let width = match npy.dtype() {
        DType::Plain(ts) if ts.type_char() == TypeChar::Float => ts.size_field(),
        other => {
            return Err(Error::format(
                path,
                format!(
                    "unsupported dtype {}, expected f4 or f8",
                    other.descr().trim()
                ),
            ))
        }
    };
    // The shape is checked against the file size first: the reader allocates
    // for the whole shape up front, and a corrupt header must not exhaust memory.
    let file_len = bytes.len() as u64;
    let need = (n as u64)
        .checked_mul(cols as u64)
        .and_then(|v| v.checked_mul(width));
    if need.is_none_or(|b| b > file_len) {
        return Err(Error::format(
            path,
            format!("truncated data: shape {shape:?} needs more bytes than the file's {file_len}"),
        ));
    }
    let read_err = |e: std::io::Error| {
        if e.kind() == std::io::ErrorKind::UnexpectedEof {
            Error::format(
                path,
                format!("truncated data: shape {shape:?} promises more values than the file holds"),
            )
        } else {
            Error::format(path, format!("cannot read data: {e}"))
        }
    };
    let flat: Vec<f32> = match width {
        4 => npy.into_vec::<f32>().map_err(read_err)?,
        8 => npy
            .into_vec::<f64>()
            .map_err(read_err)?
            .into_iter()
            .map(|v| v as f32)
            .collect(),
        w => {
            return Err(Error::format(
                path,
                format!("unsupported float width {w} bytes, expected 4 or 8"),
            ))
        }
    };
    if flat.len() != n * cols {
        return Err(Error::format(
            path,
            format!("truncated data: {} values for shape {shape:?}", flat.len()),
        ));
    }
    let data = match order {
        Order::C => flat,
        // Fortran order stores column by column; transpose to row-major.
        Order::Fortran => {
            let mut d = vec![0f32; n * cols];
            for c in 0..cols {
                for r in 0..n {
                    d[r * cols + c] = flat[c * n + r];
                }
            }
            d
        }
    };
    let pts = Points { cols, data };
    pts.validate(path)?;
    Ok(pts)
}

/// Writes `points` as a `<f4` C-order N x cols `.npy`, atomically.
pub fn write_points(path: &Path, points: &Points) -> Result<()> {
    points.validate(path)?;
    let shape = [points.len() as u64, points.cols as u64];
    crate::io::write_atomic_with(path, |w| {
        let mut writer = npyz::WriteOptions::<f32>::new()
            .default_dtype()
            .shape(&shape)
            .writer(w)
            .begin_nd()?;
        writer.extend(points.data.iter().copied())?;
        writer.finish()
    })
}
