//! A PNG reader written from the specification (W3C PNG, 2nd ed.), independent of the `image`
//! crate the project writes with: chunk layout with CRC check, IHDR, zlib-compressed IDAT
//! (inflated by `miniz_oxide`), the five scanline filters, big-endian 16-bit samples.
//! Non-interlaced greyscale / RGB / RGBA at 8 or 16 bits: what the project writes.

/// A decoded image: `samples` holds every channel value of every pixel, row-major.
pub struct SpecPng {
    pub width: usize,
    pub height: usize,
    pub bit_depth: u8,
    pub channels: usize,
    pub samples: Vec<u16>,
}

fn crc32(bytes: &[u8]) -> u32 {
    // The spec's CRC (ISO 3309 polynomial, reflected), bit by bit: slow and obviously right.
    let mut c = 0xffff_ffffu32;
    for &b in bytes {
        c ^= b as u32;
        for _ in 0..8 {
            c = if c & 1 != 0 {
                0xedb8_8320 ^ (c >> 1)
            } else {
                c >> 1
            };
        }
    }
    c ^ 0xffff_ffff
}

fn paeth(a: i32, b: i32, c: i32) -> i32 {
    let p = a + b - c;
    let (pa, pb, pc) = ((p - a).abs(), (p - b).abs(), (p - c).abs());
    if pa <= pb && pa <= pc {
        a
    } else if pb <= pc {
        b
    } else {
        c
    }
}

/// Decodes a PNG file's bytes; panics with a reason on anything the spec forbids.
pub fn decode(bytes: &[u8]) -> SpecPng {
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "PNG signature");
    let be32 = |b: &[u8]| u32::from_be_bytes([b[0], b[1], b[2], b[3]]);
    let mut pos = 8;
    let (mut ihdr, mut idat, mut ended) = (None, Vec::new(), false);
    while pos < bytes.len() {
        let len = be32(&bytes[pos..]) as usize;
        let kind = &bytes[pos + 4..pos + 8];
        let data = &bytes[pos + 8..pos + 8 + len];
        let crc = be32(&bytes[pos + 8 + len..]);
        assert_eq!(
            crc,
            crc32(&bytes[pos + 4..pos + 8 + len]),
            "CRC of chunk {:?}",
            String::from_utf8_lossy(kind)
        );
        match kind {
            b"IHDR" => ihdr = Some(data.to_vec()),
            b"IDAT" => idat.extend_from_slice(data),
            b"IEND" => ended = true,
            _ => {}
        }
        pos += 12 + len;
    }
    assert!(ended, "no IEND chunk");
    let h = ihdr.expect("IHDR");
    let (width, height) = (be32(&h[0..]) as usize, be32(&h[4..]) as usize);
    let (bit_depth, color, interlace) = (h[8], h[9], h[12]);
    assert!(bit_depth == 8 || bit_depth == 16, "bit depth {bit_depth}");
    assert_eq!(interlace, 0, "interlaced PNG");
    let channels = match color {
        0 => 1,
        2 => 3,
        6 => 4,
        c => panic!("colour type {c}"),
    };
    let raw = miniz_oxide::inflate::decompress_to_vec_zlib(&idat).expect("zlib stream");
    let bpp = channels * bit_depth as usize / 8;
    let stride = width * bpp;
    assert_eq!(raw.len(), height * (stride + 1), "inflated size");
    let mut img = vec![0u8; height * stride];
    for y in 0..height {
        let filter = raw[y * (stride + 1)];
        let line = &raw[y * (stride + 1) + 1..(y + 1) * (stride + 1)];
        for x in 0..stride {
            let a = if x >= bpp {
                img[y * stride + x - bpp]
            } else {
                0
            } as i32;
            let b = if y > 0 { img[(y - 1) * stride + x] } else { 0 } as i32;
            let c = if x >= bpp && y > 0 {
                img[(y - 1) * stride + x - bpp]
            } else {
                0
            } as i32;
            let pred = match filter {
                0 => 0,
                1 => a,
                2 => b,
                3 => (a + b) / 2,
                4 => paeth(a, b, c),
                f => panic!("filter type {f} in row {y}"),
            };
            img[y * stride + x] = (line[x] as i32 + pred) as u8;
        }
    }
    let samples = if bit_depth == 16 {
        img.chunks_exact(2)
            .map(|s| u16::from_be_bytes([s[0], s[1]]))
            .collect()
    } else {
        img.iter().map(|&v| v as u16).collect()
    };
    SpecPng {
        width,
        height,
        bit_depth,
        channels,
        samples,
    }
}

/// Reads and decodes a PNG file.
pub fn read(path: &std::path::Path) -> SpecPng {
    decode(&std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display())))
}

#[test]
fn crc_of_iend_is_the_spec_value() {
    // Every PNG ends with the same IEND chunk: its CRC is ae 42 60 82.
    assert_eq!(crc32(b"IEND"), 0xae42_6082);
}
