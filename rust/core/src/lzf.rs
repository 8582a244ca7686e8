//! LZF, the byte codec of PCD `binary_compressed` (PCL writes it with liblzf): a bounded
//! decompressor and a compressor, in safe Rust.
//!
//! The format is a sequence of runs, each starting with a control byte `c`:
//! - `c < 32`: a literal run of `c + 1` bytes that follow;
//! - otherwise a back reference: length `(c >> 5) + 2`, where a length field of 7 takes one more
//!   byte `e` (length `7 + e + 2`, at most 264), then the low 8 bits of the distance; the copy
//!   starts `((c & 0x1f) << 8 | low) + 1` bytes back in the output (at most 8192) and may overlap
//!   the bytes it writes (a repeating pattern).
//!
//! The decompressed size is not in the stream: the caller states it (PCD's header does). The
//! decoder never writes past that size, and [`decompress`] checks it against the most any stream
//! of the input's length can expand to ([`MAX_RATIO`]) before it allocates, so a 167-byte file
//! that claims 4 GiB is refused without allocating anything.

use crate::error::{invalid, Result};

/// The most output one input byte can give: a 3-byte long back reference copies 264 bytes.
pub const MAX_RATIO: usize = 88;

/// The longest back reference (7 + 255 + 2 bytes).
const MAX_MATCH: usize = 264;
/// The farthest back a reference reaches (13 bits of distance, plus one).
const MAX_DISTANCE: usize = 1 << 13;
/// The longest literal run (5 bits of length, plus one).
const MAX_LITERAL: usize = 32;
/// log2 of the compressor's hash table size.
const HASH_BITS: u32 = 14;

fn corrupt(message: &str) -> crate::error::Error {
    invalid("data", format!("corrupt LZF data ({message})"))
}

/// The largest decompressed size a stream of `compressed_len` bytes can have.
pub fn max_decompressed_len(compressed_len: usize) -> usize {
    compressed_len.saturating_mul(MAX_RATIO)
}

/// Decompresses `src` into a new buffer of exactly `expected` bytes.
///
/// Errors (`InvalidArgument` named `expected` or `data`) when `expected` exceeds what `src` can
/// expand to (checked before anything is allocated), when a run reads past the input, writes
/// past `expected` bytes or refers before the start of the output, and when the stream ends
/// before `expected` bytes are written.
pub fn decompress(src: &[u8], expected: usize) -> Result<Vec<u8>> {
    if expected > max_decompressed_len(src.len()) {
        return Err(invalid(
            "expected",
            format!(
                "{expected} bytes cannot come from {} bytes of LZF data (at most {}x)",
                src.len(),
                MAX_RATIO
            ),
        ));
    }
    let mut out = vec![0u8; expected];
    decompress_into(src, &mut out)?;
    Ok(out)
}

/// Decompresses `src` into `out`, which the stream must fill exactly.
pub fn decompress_into(src: &[u8], out: &mut [u8]) -> Result<()> {
    let expected = out.len();
    let n = src.len();
    let (mut ip, mut op) = (0usize, 0usize);
    while ip < n {
        let ctrl = usize::from(src[ip]);
        ip += 1;
        if ctrl < 32 {
            let len = ctrl + 1;
            if len > n - ip {
                return Err(corrupt("a literal run reads past the end of the input"));
            }
            if len > expected - op {
                return Err(corrupt("a literal run writes past the declared size"));
            }
            out[op..op + len].copy_from_slice(&src[ip..ip + len]);
            ip += len;
            op += len;
            continue;
        }
        let mut len = ctrl >> 5;
        if len == 7 {
            let Some(&extra) = src.get(ip) else {
                return Err(corrupt("a back reference is truncated"));
            };
            len += usize::from(extra);
            ip += 1;
        }
        let Some(&low) = src.get(ip) else {
            return Err(corrupt("a back reference is truncated"));
        };
        ip += 1;
        len += 2;
        let distance = (((ctrl & 0x1f) << 8) | usize::from(low)) + 1;
        if distance > op {
            return Err(corrupt("a back reference points before the start"));
        }
        if len > expected - op {
            return Err(corrupt("a back reference writes past the declared size"));
        }
        let from = op - distance;
        if distance >= len {
            out.copy_within(from..from + len, op);
        } else {
            // Overlapping: the pattern of `distance` bytes repeats; copy it in growing pieces.
            let mut done = 0;
            while done < len {
                let piece = (len - done).min(distance + done);
                out.copy_within(from..from + piece, op + done);
                done += piece;
            }
        }
        op += len;
    }
    if op != expected {
        return Err(corrupt(&format!(
            "the stream ends after {op} of the declared {expected} bytes"
        )));
    }
    Ok(())
}

fn hash(b: &[u8]) -> usize {
    let v = u32::from(b[0]) << 16 | u32::from(b[1]) << 8 | u32::from(b[2]);
    (v.wrapping_mul(2_654_435_761) >> (32 - HASH_BITS)) as usize
}

fn push_literals(out: &mut Vec<u8>, mut lit: &[u8]) {
    while !lit.is_empty() {
        let take = lit.len().min(MAX_LITERAL);
        // take is 1..=32, so take - 1 fits the 5-bit literal length
        out.push((take - 1) as u8);
        out.extend_from_slice(&lit[..take]);
        lit = &lit[take..];
    }
}

/// Compresses `src` into an LZF stream that liblzf's `lzf_decompress` (and [`decompress`])
/// reads back; greedy matching on a hash of 3-byte prefixes. The output is at most
/// `src.len() + src.len() / 32 + 1` bytes (incompressible data costs one byte per 32).
pub fn compress(src: &[u8]) -> Vec<u8> {
    let n = src.len();
    let mut out = Vec::with_capacity(n + n / MAX_LITERAL + 1);
    // position + 1 of the last 3-byte prefix with each hash (0: none yet)
    let mut table = vec![0usize; 1 << HASH_BITS];
    let mut lit_start = 0usize;
    let mut ip = 0usize;
    while ip + 2 < n {
        let h = hash(&src[ip..ip + 3]);
        let candidate = table[h];
        table[h] = ip + 1;
        if candidate > 0 {
            let r = candidate - 1;
            let distance = ip - r;
            if distance <= MAX_DISTANCE && src[r..r + 3] == src[ip..ip + 3] {
                let limit = MAX_MATCH.min(n - ip);
                let mut len = 3;
                while len < limit && src[r + len] == src[ip + len] {
                    len += 1;
                }
                push_literals(&mut out, &src[lit_start..ip]);
                let off = distance - 1; // < 8192: 13 bits
                let code = len - 2; // 1..=262
                let high = (off >> 8) as u8; // < 32
                if code < 7 {
                    out.push(((code as u8) << 5) | high);
                } else {
                    out.push((7 << 5) | high);
                    out.push((code - 7) as u8); // <= 255
                }
                out.push((off & 0xff) as u8);
                // let the bytes inside the match start later matches too
                let end = ip + len;
                let mut p = ip + 1;
                while p < end && p + 2 < n {
                    table[hash(&src[p..p + 3])] = p + 1;
                    p += 1;
                }
                ip = end;
                lit_start = ip;
                continue;
            }
        }
        ip += 1;
    }
    push_literals(&mut out, &src[lit_start..]);
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::error::Error;

    fn lcg(seed: &mut u64) -> u64 {
        *seed = seed
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        *seed >> 33
    }

    fn samples() -> Vec<Vec<u8>> {
        let mut seed = 7u64;
        let random: Vec<u8> = (0..100_000).map(|_| lcg(&mut seed) as u8).collect();
        let few: Vec<u8> = (0..100_000).map(|_| (lcg(&mut seed) % 4) as u8).collect();
        let floats: Vec<u8> = (0..20_000)
            .flat_map(|i| (1.0f32 + (i as f32) * 1e-3).to_le_bytes())
            .collect();
        let mut long_run = vec![0u8; 70_000];
        long_run.extend_from_slice(b"abcabcabcabcabcabcabcabcabcabcabcabcabcabcab");
        vec![
            Vec::new(),
            vec![1],
            vec![1, 2],
            vec![5, 5, 5],
            b"aaaaaaaaaa".to_vec(),
            random,
            few,
            floats,
            long_run,
        ]
    }

    #[test]
    fn round_trips() {
        for s in samples() {
            let c = compress(&s);
            assert!(
                c.len() <= s.len() + s.len() / 32 + 1,
                "{} -> {}",
                s.len(),
                c.len()
            );
            assert_eq!(decompress(&c, s.len()).unwrap(), s);
        }
    }

    #[test]
    fn compresses_repetitive_data() {
        let s = vec![42u8; 1 << 20];
        let c = compress(&s);
        assert!(c.len() * 50 < s.len(), "{}", c.len());
        assert_eq!(decompress(&c, s.len()).unwrap(), s);
    }

    #[test]
    fn reads_hand_made_streams() {
        // literal "ab", then a back reference of length 6 at distance 2: "abababab"
        let stream = [1, b'a', b'b', (4 << 5), 1];
        assert_eq!(decompress(&stream, 8).unwrap(), b"abababab");
        // a long reference: length 7 + 10 + 2 = 19 copies of the one byte before it
        let stream = [0, b'z', (7 << 5), 10, 0];
        assert_eq!(decompress(&stream, 20).unwrap(), vec![b'z'; 20]);
    }

    #[test]
    fn refuses_sizes_the_input_cannot_hold_before_allocating() {
        let err = decompress(&[0, 1], 1 << 40).unwrap_err();
        assert!(matches!(
            err,
            Error::InvalidArgument {
                name: "expected",
                ..
            }
        ));
        assert!(decompress(&[], 1).is_err());
        assert_eq!(decompress(&[], 0).unwrap(), Vec::<u8>::new());
    }

    #[test]
    fn refuses_hostile_streams() {
        let bad: [(&[u8], usize); 7] = [
            (&[5, 1, 2], 6),                // literal past the input
            (&[3, 1, 2, 3, 4], 2),          // literal past the declared size
            (&[0, 1, (1 << 5), 5], 4),      // reference before the start
            (&[0, 1, (7 << 5)], 12),        // truncated long reference
            (&[0, 1, (1 << 5)], 4),         // truncated reference
            (&[0, 1, (7 << 5), 255, 0], 9), // reference past the declared size
            (&[1, 1, 2], 5),                // stream ends early
        ];
        for (stream, expected) in bad {
            let err = decompress(stream, expected).unwrap_err();
            assert!(
                matches!(err, Error::InvalidArgument { .. }),
                "{stream:?}: {err:?}"
            );
        }
    }

    #[test]
    fn random_bytes_never_panic() {
        let mut seed = 99u64;
        for round in 0..2000 {
            let len = (lcg(&mut seed) % 64) as usize;
            let stream: Vec<u8> = (0..len).map(|_| lcg(&mut seed) as u8).collect();
            let expected = (lcg(&mut seed) % 512) as usize;
            match decompress(&stream, expected) {
                Ok(out) => assert_eq!(out.len(), expected, "round {round}"),
                Err(Error::InvalidArgument { .. }) => {}
                Err(e) => panic!("round {round}: {e:?}"),
            }
        }
    }
}
