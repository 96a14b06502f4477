//! Brute-force nearest neighbours of 256-bit binary descriptors (ORB) by Hamming distance.
//!
//! The loop verification matches two keyframes' 1,500 ORB descriptors by brute force: 2.25
//! million distances per candidate, each feeding a row's best and second best and a column's
//! best. kornia's `hamming_distance` computes one pair per call and probes the CPU on every
//! call, and the bookkeeping branches on every pair. Here a row is one call, and the minima are
//! branch-free `min`s of packed `(distance, index)` words. The portable scan is four 64-bit
//! XOR + `count_ones` per pair, which the compiler vectorises; where the CPU has AVX2 (probed
//! once per row) a hand-written kernel counts four columns at a time with a nibble lookup
//! (`scan_row_avx2`). The result is the same on every path, ties included (the first minimum
//! wins).

/// Bits of a packed word that hold the index: rows and columns beyond `2^23` are not
/// representable (see [`scan_row`]).
pub(crate) const INDEX_BITS: u32 = 23;

/// Largest row or column index [`scan_row`] can pack.
pub(crate) const MAX_INDEX: usize = (1 << INDEX_BITS) - 1;

/// `(distance, index)` in one word, ordered by distance then index. A distance is at most 256
/// (9 bits), so the word never reaches `u32::MAX`, which stands for "none".
#[inline(always)]
fn pack(distance: u32, index: u32) -> u32 {
    (distance << INDEX_BITS) | index
}

/// The distance of a packed word, `u32::MAX` for "none".
#[inline(always)]
pub(crate) fn unpack_distance(w: u32) -> u32 {
    if w == u32::MAX {
        u32::MAX
    } else {
        w >> INDEX_BITS
    }
}

/// The index of a packed word, `usize::MAX` for "none".
#[inline(always)]
pub(crate) fn unpack_index(w: u32) -> usize {
    if w == u32::MAX {
        usize::MAX
    } else {
        (w & MAX_INDEX as u32) as usize
    }
}

/// The four little-endian 64-bit words of a descriptor.
#[inline(always)]
fn words(d: &[u8; 32]) -> [u64; 4] {
    let w = |k: usize| {
        let mut b = [0u8; 8];
        b.copy_from_slice(&d[8 * k..8 * k + 8]);
        u64::from_le_bytes(b)
    };
    [w(0), w(1), w(2), w(3)]
}

/// The Hamming distance of a descriptor given by its [`words`] to `d`: four 64-bit XOR +
/// `count_ones`.
#[inline(always)]
fn distance(a: &[u64; 4], d: &[u8; 32]) -> u32 {
    let w = words(d);
    (a[0] ^ w[0]).count_ones()
        + (a[1] ^ w[1]).count_ones()
        + (a[2] ^ w[2]).count_ones()
        + (a[3] ^ w[3]).count_ones()
}

/// The best and second-best column of one row, packed (`u32::MAX`: none).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct RowBest {
    /// `(distance, column)` of the nearest column.
    pub best: u32,
    /// `(distance, column)` of the nearest other column.
    pub second: u32,
}

#[inline(always)]
fn scan_row_portable(
    a: &[u8; 32],
    row: u32,
    b: &[[u8; 32]],
    cols: &mut [u32],
    scratch: &mut [u32],
) -> RowBest {
    let a = words(a);
    for (j, ((d, col), s)) in b
        .iter()
        .zip(cols.iter_mut())
        .zip(scratch.iter_mut())
        .enumerate()
    {
        let dist = distance(&a, d);
        *s = pack(dist, j as u32);
        *col = (*col).min(pack(dist, row));
    }
    let scratch = &scratch[..b.len()];
    let best = scratch.iter().copied().fold(u32::MAX, u32::min);
    let second = scratch
        .iter()
        .map(|&w| if w == best { u32::MAX } else { w })
        .fold(u32::MAX, u32::min);
    RowBest { best, second }
}

/// The scan with AVX2, four columns at a time: the XOR of two descriptors is one 256-bit
/// register, its bits are counted by a nibble lookup (`vpshufb`) and summed per 64-bit lane
/// (`vpsadbw`); the four columns' lane sums are packed into 16-bit fields and added across the
/// lanes, so one 128-bit register holds the four distances. The packed `(distance, index)`
/// words, the column minima and a per-lane best and second best are then 4-wide `min`/`max`s.
/// About 1.5x the portable scan compiled for AVX2 (LLVM counts the four 64-bit words with
/// the same lookup but per word). The columns past the last multiple of four take the
/// portable loop.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,popcnt")]
#[allow(unsafe_code)]
fn scan_row_avx2(a: &[u8; 32], row: u32, b: &[[u8; 32]], cols: &mut [u32]) -> RowBest {
    use std::arch::x86_64::*;
    #[rustfmt::skip]
    let lut = _mm256_setr_epi8(
        0, 1, 1, 2, 1, 2, 2, 3, 1, 2, 2, 3, 2, 3, 3, 4,
        0, 1, 1, 2, 1, 2, 2, 3, 1, 2, 2, 3, 2, 3, 3, 4,
    );
    let nibble = _mm256_set1_epi8(0x0f);
    // SAFETY: `a` is 32 readable bytes; the load is unaligned.
    let va = unsafe { _mm256_loadu_si256(a.as_ptr().cast()) };
    // The four 64-bit lane sums of the bits of `a ^ d`.
    let lanes = |d: &[u8; 32]| -> __m256i {
        // SAFETY: `d` is 32 readable bytes; the load is unaligned.
        let x = _mm256_xor_si256(va, unsafe { _mm256_loadu_si256(d.as_ptr().cast()) });
        let lo = _mm256_shuffle_epi8(lut, _mm256_and_si256(x, nibble));
        let hi = _mm256_shuffle_epi8(lut, _mm256_and_si256(_mm256_srli_epi16(x, 4), nibble));
        _mm256_sad_epu8(_mm256_add_epi8(lo, hi), _mm256_setzero_si256())
    };
    let n4 = b.len() / 4 * 4;
    let cols = &mut cols[..b.len()];
    let mine = _mm_set1_epi32(row as i32);
    let (mut vbest, mut vsecond) = (_mm_set1_epi32(-1), _mm_set1_epi32(-1));
    for (j, (quad, cq)) in b[..n4]
        .chunks_exact(4)
        .zip(cols[..n4].chunks_exact_mut(4))
        .enumerate()
    {
        let (s0, s1, s2, s3) = (
            lanes(&quad[0]),
            lanes(&quad[1]),
            lanes(&quad[2]),
            lanes(&quad[3]),
        );
        // Each 64-bit lane: the four columns' partial sums in 16-bit fields (each <= 64).
        let p = _mm256_or_si256(
            _mm256_or_si256(s0, _mm256_slli_epi64(s1, 16)),
            _mm256_or_si256(_mm256_slli_epi64(s2, 32), _mm256_slli_epi64(s3, 48)),
        );
        let h = _mm_add_epi16(_mm256_castsi256_si128(p), _mm256_extracti128_si256(p, 1));
        let h = _mm_add_epi16(h, _mm_unpackhi_epi64(h, h));
        let dist = _mm_slli_epi32(_mm_cvtepu16_epi32(h), INDEX_BITS as i32);
        let first = (4 * j) as i32;
        let packed = _mm_or_si128(
            dist,
            _mm_add_epi32(_mm_set1_epi32(first), _mm_setr_epi32(0, 1, 2, 3)),
        );
        vsecond = _mm_min_epu32(vsecond, _mm_max_epu32(vbest, packed));
        vbest = _mm_min_epu32(vbest, packed);
        // SAFETY: `cq` is 4 writable u32 (16 bytes); the accesses are unaligned.
        unsafe {
            let c = _mm_loadu_si128(cq.as_ptr().cast());
            _mm_storeu_si128(
                cq.as_mut_ptr().cast(),
                _mm_min_epu32(c, _mm_or_si128(dist, mine)),
            );
        }
    }
    // The row's two smallest words are among the lanes' bests and seconds.
    let (mut best, mut second) = (u32::MAX, u32::MAX);
    let mut push = |w: u32| {
        if w < best {
            (second, best) = (best, w);
        } else if w < second {
            second = w;
        }
    };
    let (mut lb, mut ls) = ([0u32; 4], [0u32; 4]);
    // SAFETY: `lb` and `ls` are 4 writable u32 (16 bytes); the stores are unaligned.
    unsafe {
        _mm_storeu_si128(lb.as_mut_ptr().cast(), vbest);
        _mm_storeu_si128(ls.as_mut_ptr().cast(), vsecond);
    }
    lb.into_iter().chain(ls).for_each(&mut push);
    let aw = words(a);
    for (j, (d, col)) in b.iter().zip(cols.iter_mut()).enumerate().skip(n4) {
        let dist = distance(&aw, d);
        push(pack(dist, j as u32));
        *col = (*col).min(pack(dist, row));
    }
    RowBest { best, second }
}

/// Scans row `row` (descriptor `a`) against every descriptor of `b`: returns the row's best
/// and second-best columns, and lowers each column's packed best `cols[j]` (start it at
/// `u32::MAX`) to `(distance, row)` where this row is nearer, or as near with a smaller row
/// index. `scratch` is working space. `cols` and `scratch` must hold at least `b.len()`
/// entries; `row` and `b.len() - 1` must be at most [`MAX_INDEX`].
pub(crate) fn scan_row(
    a: &[u8; 32],
    row: usize,
    b: &[[u8; 32]],
    cols: &mut [u32],
    scratch: &mut [u32],
) -> RowBest {
    assert!(
        cols.len() >= b.len() && scratch.len() >= b.len(),
        "scan_row: cols or scratch shorter than b"
    );
    assert!(
        row <= MAX_INDEX && b.len() <= MAX_INDEX + 1,
        "scan_row: index beyond 2^23"
    );
    let row = row as u32;
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("popcnt")
    {
        #[allow(unsafe_code)]
        // SAFETY: the CPU has both features that `scan_row_avx2` is compiled for.
        return unsafe { scan_row_avx2(a, row, b, cols) };
    }
    scan_row_portable(a, row, b, cols, scratch)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn bytewise(a: &[u8; 32], b: &[u8; 32]) -> u32 {
        a.iter().zip(b).map(|(x, y)| (x ^ y).count_ones()).sum()
    }

    /// Each row's (best column, best distance, second distance) and each column's (best
    /// distance, best row).
    type Naive = (Vec<(usize, u32, u32)>, Vec<(u32, usize)>);

    /// The branchy reference: first minimum wins.
    fn naive(a: &[[u8; 32]], b: &[[u8; 32]]) -> Naive {
        let mut cols = vec![(u32::MAX, usize::MAX); b.len()];
        let rows = a
            .iter()
            .enumerate()
            .map(|(i, da)| {
                let (mut bj, mut bd, mut sd) = (usize::MAX, u32::MAX, u32::MAX);
                for (j, db) in b.iter().enumerate() {
                    let d = bytewise(da, db);
                    if d < bd {
                        (sd, bd, bj) = (bd, d, j);
                    } else if d < sd {
                        sd = d;
                    }
                    if d < cols[j].0 {
                        cols[j] = (d, i);
                    }
                }
                (bj, bd, sd)
            })
            .collect();
        (rows, cols)
    }

    #[test]
    fn scan_row_gives_the_naive_minima_with_ties_on_every_path() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        let mut desc = || {
            let mut d = [0u8; 32];
            rng.fill(&mut d[..]);
            d
        };
        let a: Vec<[u8; 32]> = (0..40).map(|_| desc()).collect();
        let mut b: Vec<[u8; 32]> = (0..257).map(|_| desc()).collect();
        // Exact copies (distance 0, repeated: ties in rows and columns), a complement (256)
        // and near copies one bit apart.
        b[10] = a[3];
        b[200] = a[3];
        b[11] = a[5].map(|x| !x);
        let mut near = a[7];
        near[0] ^= 1;
        b[12] = near;
        b[13] = near;
        let mut a = a;
        a[30] = a[3];
        let (want_rows, want_cols) = naive(&a, &b);
        assert_eq!(
            want_rows[3],
            (10, 0, 0),
            "tie in a row: first column, second at 0"
        );
        assert_eq!(want_cols[10], (0, 3), "tie in a column: first row");

        type Scan = fn(&[u8; 32], u32, &[[u8; 32]], &mut [u32], &mut [u32]) -> RowBest;
        let mut paths: Vec<(&str, Scan)> =
            vec![("portable", |a, r, b, c, s| scan_row_portable(a, r, b, c, s))];
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("popcnt")
        {
            // The AVX2 kernel needs no scratch.
            paths.push(("avx2", |a, r, b, c, _| {
                #[allow(unsafe_code)]
                // SAFETY: both features were detected just above.
                unsafe {
                    scan_row_avx2(a, r, b, c)
                }
            }));
        }
        paths.push(("dispatch", |a, r, b, c, s| scan_row(a, r as usize, b, c, s)));
        for (name, scan) in paths {
            let mut cols = vec![u32::MAX; b.len() + 1];
            let mut scratch = vec![0; b.len()];
            for (i, da) in a.iter().enumerate() {
                let r = scan(da, i as u32, &b, &mut cols, &mut scratch);
                let (bj, bd, sd) = want_rows[i];
                assert_eq!(
                    (unpack_index(r.best), unpack_distance(r.best)),
                    (bj, bd),
                    "{name}: row {i} best"
                );
                assert_eq!(unpack_distance(r.second), sd, "{name}: row {i} second");
            }
            for (j, &(d, i)) in want_cols.iter().enumerate() {
                assert_eq!(
                    (unpack_distance(cols[j]), unpack_index(cols[j])),
                    (d, i),
                    "{name}: column {j}"
                );
            }
            assert_eq!(
                cols[b.len()],
                u32::MAX,
                "{name}: past b.len() is left alone"
            );
        }
    }

    #[test]
    fn one_column_has_no_second_best() {
        let (a, b) = ([0u8; 32], [[255u8; 32]]);
        let mut cols = [u32::MAX];
        let r = scan_row(&a, 4, &b, &mut cols, &mut [0]);
        assert_eq!((unpack_index(r.best), unpack_distance(r.best)), (0, 256));
        assert_eq!(
            (unpack_index(r.second), unpack_distance(r.second)),
            (usize::MAX, u32::MAX)
        );
        assert_eq!((unpack_distance(cols[0]), unpack_index(cols[0])), (256, 4));
    }
}
