//! Export to NumPy's `.npz` (a zip of `.npy` arrays, stored uncompressed) with D4RL/DSRL keys,
//! so CORL, OSRL and d3rlpy load it unchanged.

use std::io::Write;

use super::{Dataset, Split};
use crate::error::{Error, Result};

/// One `.npy` v1.0 file: magic, header dict padded to a multiple of 64 bytes, raw little-endian data.
fn npy(descr: &str, shape: &[usize], data: &[u8]) -> Vec<u8> {
    let shape_text = match shape {
        [n] => format!("({n},)"),
        dims => format!("({})", dims.iter().map(|d| d.to_string()).collect::<Vec<_>>().join(", ")),
    };
    let mut header = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape_text}, }}");
    let unpadded = 10 + header.len() + 1;
    header.push_str(&" ".repeat((64 - unpadded % 64) % 64));
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + data.len());
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    out.extend_from_slice(data);
    out
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// The train split (and, if present, the validation split under `val_*` keys) as npz bytes.
pub fn to_bytes(dataset: &Dataset) -> Result<Vec<u8>> {
    let io = |e: std::io::Error| Error::Dataset(format!("cannot write npz: {e}"));
    let mut arrays: Vec<(String, Vec<u8>)> = Vec::new();
    for (split, prefix) in [(Split::Train, ""), (Split::Validation, "val_")] {
        let f = dataset.flat(split);
        if f.is_empty() && split == Split::Validation {
            continue;
        }
        let (n, od, ad) = (f.len(), f.observation_dim, f.action_dim);
        let bools = |v: &[u8]| npy("|b1", &[n], &v.iter().map(|&b| (b != 0) as u8).collect::<Vec<_>>());
        arrays.push((format!("{prefix}observations"), npy("<f4", &[n, od], &f32_bytes(&f.observations))));
        arrays.push((format!("{prefix}next_observations"), npy("<f4", &[n, od], &f32_bytes(&f.next_observations))));
        arrays.push((format!("{prefix}actions"), npy("<f4", &[n, ad], &f32_bytes(&f.actions))));
        arrays.push((format!("{prefix}rewards"), npy("<f4", &[n], &f32_bytes(&f.rewards))));
        arrays.push((format!("{prefix}costs"), npy("<f4", &[n], &f32_bytes(&f.costs))));
        arrays.push((format!("{prefix}terminals"), bools(&f.terminals)));
        arrays.push((format!("{prefix}timeouts"), bools(&f.timeouts)));
        let starts: Vec<u8> = f.episode_starts.iter().flat_map(|&s| (s as i64).to_le_bytes()).collect();
        arrays.push((format!("{prefix}episode_starts"), npy("<i8", &[f.episode_starts.len()], &starts)));
    }
    let mut zip = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let options =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored).large_file(true);
    for (name, bytes) in &arrays {
        zip.start_file(format!("{name}.npy"), options).map_err(|e| Error::Dataset(format!("cannot write npz: {e}")))?;
        zip.write_all(bytes).map_err(io)?;
    }
    let cursor = zip.finish().map_err(|e| Error::Dataset(format!("cannot write npz: {e}")))?;
    Ok(cursor.into_inner())
}
