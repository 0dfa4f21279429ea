//! The 256-bit kernels: a register tile of [`ROWS`] rows x one block of 16 channels (two registers of 8 i32 lanes).
//!
//! - AVX-VNNI (Intel since Alder Lake, AMD since Zen 5): `vpdpbusd` on 256-bit registers, the stored u8 activations
//!   (x + 128) against the i8 weights; the epilogue takes off 128 · Σw as the 512-bit kernel does.
//! - AVX2: `vpmaddubsw` multiplies u8 by i8 into saturating i16 pairs, so the activations enter as |x| against the
//!   weights carrying x's sign (`vpsignb`): each pair is at most 2 · 127 · 127 < 2¹⁵, exact; `vpmaddwd` by 1 widens
//!   the pairs to i32. Four instructions per 32 products where VNNI needs one.

use std::arch::x86_64::*;

use super::{Tile, BLOCK};

/// Rows of a register tile.
const ROWS: usize = 4;

pub(super) fn supported() -> bool {
    is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma")
}

pub(super) fn vnni_supported() -> bool {
    supported() && is_x86_feature_detected!("avxvnni")
}

/// # Safety
/// The CPU has AVX2 and FMA (and AVX-VNNI if `vnni`), and the tile's output part is this thread's alone.
pub(super) unsafe fn tile(t: &Tile, vnni: bool) {
    let (_, blocks) = t.panel_channels();
    for block in 0..blocks {
        let mut row = t.rows.start;
        while row < t.rows.end {
            let rows = ROWS.min(t.rows.end - row);
            macro_rules! run {
                ($kernel:ident) => {
                    match rows {
                        1 => $kernel::<1>(t, row, block, blocks),
                        2 => $kernel::<2>(t, row, block, blocks),
                        3 => $kernel::<3>(t, row, block, blocks),
                        _ => $kernel::<4>(t, row, block, blocks),
                    }
                };
            }
            if vnni {
                run!(rows_x_block_vnni)
            } else {
                run!(rows_x_block_avx2)
            }
            row += rows;
        }
    }
}

/// One kernel per instruction set from the same body: `$vnni` picks the integer step and whether the sums carry the
/// +128 of the u8 storage.
macro_rules! rows_x_block {
    ($name:ident, $features:literal, $vnni:literal) => {
        #[target_feature(enable = $features)]
        unsafe fn $name<const R: usize>(t: &Tile, row0: usize, block: usize, blocks: usize) {
            const { assert!(R <= ROWS) };
            let k4 = t.k4();
            let a: [*const u8; R] = std::array::from_fn(|r| t.row_data(row0 + r));
            let mut w = t.panel_data().add(block * BLOCK * 4);
            let (flip, ones) = (_mm256_set1_epi8(-128), _mm256_set1_epi16(1));
            let mut acc = [[_mm256_setzero_si256(); 2]; R];
            for g in 0..k4 {
                let wv = [_mm256_loadu_si256(w as *const __m256i), _mm256_loadu_si256(w.add(32) as *const __m256i)];
                for r in 0..R {
                    let stored = _mm256_set1_epi32((a[r].add(g * 4) as *const i32).read_unaligned());
                    if $vnni {
                        for h in 0..2 {
                            acc[r][h] = _mm256_dpbusd_avx_epi32(acc[r][h], stored, wv[h]);
                        }
                    } else {
                        // flipping the top bit of the stored u8 (x + 128) gives x as i8
                        let x = _mm256_xor_si256(stored, flip);
                        let magnitude = _mm256_abs_epi8(x);
                        for h in 0..2 {
                            let pairs = _mm256_maddubs_epi16(magnitude, _mm256_sign_epi8(wv[h], x));
                            acc[r][h] = _mm256_add_epi32(acc[r][h], _mm256_madd_epi16(pairs, ones));
                        }
                    }
                }
                w = w.add(blocks * BLOCK * 4);
            }
            let (c0, _) = t.panel_channels();
            let (row_scales, scales, offsets, bias) = t.scales();
            for r in 0..R {
                let out = t.out_row(row0 + r);
                let row_scale = _mm256_set1_ps(row_scales[row0 + r]);
                for h in 0..2 {
                    let c = c0 + block * BLOCK + h * 8;
                    if c >= t.n() {
                        break;
                    }
                    let sum = if $vnni {
                        _mm256_sub_epi32(acc[r][h], _mm256_loadu_si256(offsets.as_ptr().add(c) as *const __m256i))
                    } else {
                        acc[r][h]
                    };
                    let scale = _mm256_mul_ps(_mm256_loadu_ps(scales.as_ptr().add(c)), row_scale);
                    let y = _mm256_fmadd_ps(_mm256_cvtepi32_ps(sum), scale, _mm256_loadu_ps(bias.as_ptr().add(c)));
                    let valid = (t.n() - c).min(8);
                    if valid == 8 {
                        _mm256_storeu_ps(out.add(c), y);
                    } else {
                        let mut lanes = [0f32; 8];
                        _mm256_storeu_ps(lanes.as_mut_ptr(), y);
                        std::ptr::copy_nonoverlapping(lanes.as_ptr(), out.add(c), valid);
                    }
                }
            }
        }
    };
}

rows_x_block!(rows_x_block_avx2, "avx2,fma", false);
rows_x_block!(rows_x_block_vnni, "avx2,fma,avxvnni", true);
