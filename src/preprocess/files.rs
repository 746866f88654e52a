//! Point clouds from files, for `endfuser infer`: KITTI `.bin` (4 × float32 per point), `.npy` (N × ≥3, float32 or
//! float64, C order) and `.pcd` (ascii or binary). Each comes back as packed little-endian xyz float32, which then
//! goes through the same [`super::lidar`] decoder as a PointCloud2.
use super::error::PreprocessError;
use std::path::Path;

fn err(path: &Path, msg: impl std::fmt::Display) -> PreprocessError {
    PreprocessError::File(format!("{}: {msg}", path.display()))
}

/// Packed xyz float32 points (12 bytes each, little-endian).
pub fn load_points(path: &Path) -> Result<Vec<u8>, PreprocessError> {
    let bytes = std::fs::read(path).map_err(|e| err(path, e))?;
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
    let xyz: Vec<[f32; 3]> = match ext.as_str() {
        "bin" => parse_kitti_bin(&bytes).map_err(|m| err(path, m))?,
        "npy" => parse_npy(&bytes).map_err(|m| err(path, m))?,
        "pcd" => parse_pcd(&bytes).map_err(|m| err(path, m))?,
        other => return Err(err(path, format!("unknown point-cloud extension `.{other}` (use .bin, .npy or .pcd)"))),
    };
    Ok(xyz.iter().flat_map(|p| p.iter().flat_map(|v| v.to_le_bytes())).collect())
}

fn parse_kitti_bin(b: &[u8]) -> Result<Vec<[f32; 3]>, String> {
    if b.len() % 16 != 0 {
        return Err(format!("{} bytes is not a multiple of 16 (x, y, z, intensity as float32)", b.len()));
    }
    Ok(b.chunks_exact(16).map(|c| [0, 4, 8].map(|o| f32::from_le_bytes(c[o..o + 4].try_into().unwrap()))).collect())
}

fn parse_npy(b: &[u8]) -> Result<Vec<[f32; 3]>, String> {
    if b.len() < 10 || &b[..6] != b"\x93NUMPY" {
        return Err("not a .npy file".into());
    }
    let (hlen, hstart) = match b[6] {
        1 => (u16::from_le_bytes([b[8], b[9]]) as usize, 10),
        2 | 3 => (u32::from_le_bytes(b[8..12].try_into().unwrap()) as usize, 12),
        v => return Err(format!("unsupported .npy version {v}")),
    };
    let header = std::str::from_utf8(b.get(hstart..hstart + hlen).ok_or("truncated header")?).map_err(|e| e.to_string())?;
    let descr = header.split("'descr':").nth(1).and_then(|s| s.split('\'').nth(1)).ok_or("no descr")?;
    if header.contains("'fortran_order': True") {
        return Err("fortran_order arrays are not supported".into());
    }
    let shape_s = header.split("'shape':").nth(1).and_then(|s| s.split('(').nth(1)).and_then(|s| s.split(')').next()).ok_or("no shape")?;
    let shape: Vec<usize> = shape_s.split(',').filter(|s| !s.trim().is_empty()).map(|s| s.trim().parse().map_err(|_| format!("bad shape `{shape_s}`"))).collect::<Result<_, _>>()?;
    let (n, cols) = match shape.as_slice() {
        [n, c] if *c >= 3 => (*n, *c),
        _ => return Err(format!("expected shape (N, ≥3), got {shape:?}")),
    };
    let (size, f64_, be) = match descr {
        "<f4" | "=f4" => (4, false, false),
        ">f4" => (4, false, true),
        "<f8" | "=f8" => (8, true, false),
        ">f8" => (8, true, true),
        d => return Err(format!("unsupported dtype `{d}` (need float32 or float64)")),
    };
    let data = &b[hstart + hlen..];
    if data.len() < n * cols * size {
        return Err(format!("data has {} bytes, shape needs {}", data.len(), n * cols * size));
    }
    let rd = |i: usize| -> f32 {
        let s = &data[i * size..(i + 1) * size];
        match (f64_, be) {
            (false, false) => f32::from_le_bytes(s.try_into().unwrap()),
            (false, true) => f32::from_be_bytes(s.try_into().unwrap()),
            (true, false) => f64::from_le_bytes(s.try_into().unwrap()) as f32,
            (true, true) => f64::from_be_bytes(s.try_into().unwrap()) as f32,
        }
    };
    Ok((0..n).map(|r| [rd(r * cols), rd(r * cols + 1), rd(r * cols + 2)]).collect())
}

fn parse_pcd(b: &[u8]) -> Result<Vec<[f32; 3]>, String> {
    // Header lines up to and including DATA.
    let mut pos = 0;
    let (mut fields, mut sizes, mut types, mut counts) = (vec![], vec![], vec![], vec![]);
    let mut points = 0usize;
    let data_kind;
    loop {
        let end = b[pos..].iter().position(|&c| c == b'\n').ok_or("PCD header has no DATA line")? + pos;
        let line = std::str::from_utf8(&b[pos..end]).map_err(|e| e.to_string())?.trim().to_string();
        pos = end + 1;
        let mut it = line.split_whitespace();
        let key = it.next().unwrap_or("");
        let rest: Vec<String> = it.map(String::from).collect();
        match key {
            "FIELDS" => fields = rest,
            "SIZE" => sizes = rest.iter().map(|s| s.parse::<usize>()).collect::<Result<_, _>>().map_err(|e| e.to_string())?,
            "TYPE" => types = rest,
            "COUNT" => counts = rest.iter().map(|s| s.parse::<usize>()).collect::<Result<_, _>>().map_err(|e| e.to_string())?,
            "POINTS" => points = rest.first().ok_or("POINTS without a value")?.parse().map_err(|_| "bad POINTS")?,
            "DATA" => {
                data_kind = rest.first().cloned().unwrap_or_default();
                break;
            }
            _ => {}
        }
    }
    if counts.is_empty() {
        counts = vec![1; fields.len()];
    }
    if sizes.len() != fields.len() || types.len() != fields.len() || counts.len() != fields.len() {
        return Err("FIELDS, SIZE, TYPE and COUNT disagree in length".into());
    }
    let idx = |n: &str| fields.iter().position(|f| f == n).ok_or(format!("PCD has no `{n}` field"));
    let axes = [idx("x")?, idx("y")?, idx("z")?];
    for &a in &axes {
        if types[a] != "F" || !(sizes[a] == 4 || sizes[a] == 8) {
            return Err(format!("field `{}` must be F4 or F8", fields[a]));
        }
    }
    match data_kind.as_str() {
        "ascii" => {
            let text = std::str::from_utf8(&b[pos..]).map_err(|e| e.to_string())?;
            // Column index of each field's first element.
            let col: Vec<usize> = counts.iter().scan(0, |acc, c| { let s = *acc; *acc += c; Some(s) }).collect();
            text.lines()
                .filter(|l| !l.trim().is_empty())
                .take(points)
                .map(|l| {
                    let v: Vec<&str> = l.split_whitespace().collect();
                    let get = |a: usize| v.get(col[a]).ok_or("short PCD row".to_string()).and_then(|s| s.parse::<f32>().map_err(|e| e.to_string()));
                    Ok([get(axes[0])?, get(axes[1])?, get(axes[2])?])
                })
                .collect()
        }
        "binary" => {
            let off: Vec<usize> = sizes.iter().zip(&counts).scan(0, |acc, (s, c)| { let o = *acc; *acc += s * c; Some(o) }).collect();
            let step: usize = sizes.iter().zip(&counts).map(|(s, c)| s * c).sum();
            let data = &b[pos..];
            if data.len() < points * step {
                return Err(format!("binary data has {} bytes, {points} points need {}", data.len(), points * step));
            }
            let rd = |p: &[u8], a: usize| -> f32 {
                let s = &p[off[a]..off[a] + sizes[a]];
                if sizes[a] == 4 { f32::from_le_bytes(s.try_into().unwrap()) } else { f64::from_le_bytes(s.try_into().unwrap()) as f32 }
            };
            Ok(data.chunks_exact(step).take(points).map(|p| [rd(p, axes[0]), rd(p, axes[1]), rd(p, axes[2])]).collect())
        }
        other => Err(format!("PCD DATA `{other}` is not supported (ascii or binary)")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn f32s(b: &[u8]) -> Vec<f32> {
        b.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect()
    }

    #[test]
    fn kitti_npy_and_pcd_agree() {
        let dir = tempfile::tempdir().unwrap();
        let pts = [[1.0f32, -2.0, 0.5], [10.0, 5.0, 1.5]];
        // KITTI: x y z intensity
        let bin: Vec<u8> = pts.iter().flat_map(|p| [p[0], p[1], p[2], 0.7].into_iter().flat_map(|v| v.to_le_bytes())).collect();
        std::fs::write(dir.path().join("a.bin"), &bin).unwrap();
        // npy float64 (N, 4)
        let header = "{'descr': '<f8', 'fortran_order': False, 'shape': (2, 4), }";
        let mut h = header.to_string();
        while (10 + h.len() + 1) % 64 != 0 {
            h.push(' ');
        }
        h.push('\n');
        let mut npy = b"\x93NUMPY\x01\x00".to_vec();
        npy.extend((h.len() as u16).to_le_bytes());
        npy.extend(h.as_bytes());
        for p in &pts {
            for v in [p[0], p[1], p[2], 9.0] {
                npy.extend((v as f64).to_le_bytes());
            }
        }
        std::fs::write(dir.path().join("a.npy"), &npy).unwrap();
        // PCD ascii with intensity first
        let ascii = "# .PCD v0.7\nVERSION 0.7\nFIELDS intensity x y z\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA ascii\n0.7 1 -2 0.5\n0.7 10 5 1.5\n";
        std::fs::write(dir.path().join("a.pcd"), ascii).unwrap();
        // PCD binary, x y z as F8 plus a padding field
        let mut pb = b"VERSION 0.7\nFIELDS x y z _\nSIZE 8 8 8 4\nTYPE F F F U\nCOUNT 1 1 1 1\nWIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA binary\n".to_vec();
        for p in &pts {
            for v in p {
                pb.extend((*v as f64).to_le_bytes());
            }
            pb.extend([0u8; 4]);
        }
        std::fs::write(dir.path().join("b.pcd"), &pb).unwrap();
        let want = vec![1.0, -2.0, 0.5, 10.0, 5.0, 1.5];
        for f in ["a.bin", "a.npy", "a.pcd", "b.pcd"] {
            assert_eq!(f32s(&load_points(&dir.path().join(f)).unwrap()), want, "{f}");
        }
        std::fs::write(dir.path().join("bad.bin"), [0u8; 15]).unwrap();
        assert!(load_points(&dir.path().join("bad.bin")).unwrap_err().to_string().contains("bad.bin"));
    }
}
