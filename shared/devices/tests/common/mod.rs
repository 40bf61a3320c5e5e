//! Test helpers shared by the parsers' property tests (fuzz.rs, fuzz_xsens.rs).

use rand::RngExt;
use rand_chacha::ChaCha8Rng;

/// Kinds of damage [`damage`] does, by class index.
pub const DAMAGE_CLASSES: usize = 6;

/// Damages one encoded frame in place, by damage class `class` (0: one bit flipped, 1: 2–5
/// bits, 2: a byte dropped, 3: a byte duplicated, 4: cut short, 5: garbage inside, made by the
/// format's own `garbage`).
pub fn damage(
    f: &mut Vec<u8>,
    class: usize,
    rng: &mut ChaCha8Rng,
    garbage: fn(&mut ChaCha8Rng, usize) -> Vec<u8>,
) {
    let len = f.len();
    match class {
        0 => {
            let bit = rng.random_range(0..len * 8);
            f[bit / 8] ^= 1 << (bit % 8);
        }
        1 => {
            // 2–5 distinct bits (a bit flipped twice would be no damage).
            let mut bits: Vec<usize> = Vec::new();
            while bits.len() < rng.random_range(2..6) {
                let bit = rng.random_range(0..len * 8);
                if !bits.contains(&bit) {
                    bits.push(bit);
                }
            }
            for bit in bits {
                f[bit / 8] ^= 1 << (bit % 8);
            }
        }
        2 => {
            f.remove(rng.random_range(0..len));
        }
        3 => {
            // Duplicate a byte inside the frame (a copy of the first byte would only put one
            // byte of garbage before an intact frame) followed by a different one.
            let p = rng.random_range(1..len - 1);
            let b = f[p];
            f.insert(p, b);
            if f[p + 2] == b {
                f[p + 2] ^= 0x80;
            }
        }
        4 => {
            f.truncate(rng.random_range(0..len - 1));
        }
        _ => {
            // Strictly inside: garbage before or after the frame leaves it intact.
            let at = rng.random_range(1..len);
            let n = rng.random_range(1..32);
            let g = garbage(rng, n);
            f.splice(at..at, g);
        }
    }
}
