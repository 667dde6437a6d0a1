//! COCO run-length encoding of binary masks, byte-identical to pycocotools.
//!
//! pycocotools (`maskApi.c`: `rleEncode`, `rleToString`) scans the mask in column-major order (down
//! each column, columns left to right), counts alternating runs starting with a run of zeros (possibly
//! empty), and packs the counts into an ASCII string: from the third count on, each count is stored
//! as the difference to the count two before it, then written in 5-bit groups, least significant
//! first, each group + 48 as one character, with bit 0x20 marking "more groups follow" and the sign
//! carried by bit 0x10 of the last group. hotcoco 1.3 implements the same, but it is a whole COCO
//! toolkit; these forty lines avoid the dependency and are checked against pycocotools itself by
//! `tests/check_pycocotools.py`.

/// Run lengths of a row-major `height x width` mask (`mask[y * width + x]`, nonzero = set), in COCO
/// order: column-major, starting with a (possibly empty) run of unset pixels.
pub fn counts(mask: &[bool], width: usize, height: usize) -> Vec<u32> {
    assert_eq!(
        mask.len(),
        width * height,
        "mask length must be width * height"
    );
    let mut counts = Vec::new();
    let mut current = false;
    let mut run = 0u32;
    for x in 0..width {
        for y in 0..height {
            let value = mask[y * width + x];
            if value != current {
                counts.push(run);
                run = 0;
                current = value;
            }
            run += 1;
        }
    }
    counts.push(run);
    counts
}

/// The compressed string form of run lengths (pycocotools `rleToString`).
pub fn counts_to_string(counts: &[u32]) -> String {
    let mut out = String::new();
    for (i, &count) in counts.iter().enumerate() {
        let mut x = i64::from(count);
        if i > 2 {
            x -= i64::from(counts[i - 2]);
        }
        loop {
            let mut c = (x & 0x1f) as u8;
            x >>= 5;
            let more = if c & 0x10 != 0 { x != -1 } else { x != 0 };
            if more {
                c |= 0x20;
            }
            out.push(char::from(c + 48));
            if !more {
                break;
            }
        }
    }
    out
}

/// Parses the compressed string form back into run lengths (pycocotools `rleFrString`), `None` if
/// the string is malformed.
pub fn string_to_counts(s: &str) -> Option<Vec<u32>> {
    let bytes = s.as_bytes();
    let mut counts: Vec<u32> = Vec::new();
    let mut p = 0;
    while p < bytes.len() {
        let mut x: i64 = 0;
        let mut k = 0;
        loop {
            let byte = *bytes.get(p)?;
            if !(48..48 + 64).contains(&byte) {
                return None;
            }
            let c = i64::from(byte - 48);
            x |= (c & 0x1f) << (5 * k);
            let more = c & 0x20 != 0;
            p += 1;
            k += 1;
            if !more {
                if c & 0x10 != 0 {
                    x |= -1i64 << (5 * k);
                }
                break;
            }
            if k > 12 {
                return None;
            }
        }
        let m = counts.len();
        if m > 2 {
            x += i64::from(counts[m - 2]);
        }
        counts.push(u32::try_from(x).ok()?);
    }
    Some(counts)
}

/// COCO compressed RLE string of a row-major `height x width` mask.
pub fn encode(mask: &[bool], width: usize, height: usize) -> String {
    counts_to_string(&counts(mask, width, height))
}

/// Decodes run lengths into a row-major `height x width` mask; `None` if the runs do not cover the
/// mask exactly.
pub fn decode_counts(counts: &[u32], width: usize, height: usize) -> Option<Vec<bool>> {
    let total: u64 = counts.iter().map(|&c| u64::from(c)).sum();
    if total != (width * height) as u64 {
        return None;
    }
    let mut mask = vec![false; width * height];
    let mut index = 0usize;
    for (i, &count) in counts.iter().enumerate() {
        let value = i % 2 == 1;
        for _ in 0..count {
            // Column-major index -> row-major position.
            let (x, y) = (index / height, index % height);
            mask[y * width + x] = value;
            index += 1;
        }
    }
    Some(mask)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_are_column_major_and_start_with_zeros() {
        // 2 x 3 mask (height 2, width 3), row-major:
        // 1 0 1
        // 1 0 0
        let mask = [true, false, true, true, false, false];
        assert_eq!(counts(&mask, 3, 2), vec![0, 2, 2, 1, 1]);
        let empty = [false; 6];
        assert_eq!(counts(&empty, 3, 2), vec![6]);
    }

    #[test]
    fn string_matches_hand_computed_pycocotools_encoding() {
        // counts [0, 2, 2, 1, 1]: 0 -> '0', 2 -> '2', 2 -> '2', 1 - 2 = -1 -> 0x1f + 48 = 'O',
        // 1 - 2 = -1 -> 'O'.
        assert_eq!(counts_to_string(&[0, 2, 2, 1, 1]), "022OO");
        // 100 = 0b11_00100: low group 4 (| 0x20 more) -> 'T', then 3 -> '3'.
        assert_eq!(counts_to_string(&[100]), "T3");
    }

    #[test]
    fn string_round_trips_through_decode() {
        let width = 37;
        let height = 23;
        let mask: Vec<bool> = (0..width * height)
            .map(|i| {
                let (x, y) = (i % width, i / width);
                (x * x + 3 * y * y) % 97 < 40 || (x > 30 && y < 4)
            })
            .collect();
        let s = encode(&mask, width, height);
        let parsed = string_to_counts(&s).expect("valid string");
        assert_eq!(parsed, counts(&mask, width, height));
        assert_eq!(decode_counts(&parsed, width, height).expect("covers"), mask);
        assert!(decode_counts(&parsed, width, height + 1).is_none());
    }
}
