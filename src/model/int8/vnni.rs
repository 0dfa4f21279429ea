//! The AVX512-VNNI kernel: a register tile of [`ROWS`] rows x up to 4 blocks of 16 channels, each step one broadcast
//! of 4 activation bytes per row and one `vpdpbusd` per (row, block): 64 u8 x i8 products summed into 16 i32 lanes.
//! 24 accumulators + 4 weight registers of the 32.

use std::arch::x86_64::*;

use super::{Tile, BLOCK, PANEL_BLOCKS};

/// Rows of a register tile.
const ROWS: usize = 6;

pub(super) fn supported() -> bool {
    is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("avx512bw") && is_x86_feature_detected!("avx512vnni")
}

/// # Safety
/// The CPU has AVX512-F/BW/VNNI, and the tile's output part is this thread's alone.
pub(super) unsafe fn tile(t: &Tile) {
    let (_, blocks) = t.panel_channels();
    let mut row = t.rows.start;
    while row < t.rows.end {
        let rows = ROWS.min(t.rows.end - row);
        macro_rules! run {
            ($($r:literal)*) => {
                match (rows, blocks) {
                    $(($r, 1) => rows_x_blocks::<$r, 1>(t, row), ($r, 2) => rows_x_blocks::<$r, 2>(t, row),
                      ($r, 3) => rows_x_blocks::<$r, 3>(t, row), ($r, 4) => rows_x_blocks::<$r, 4>(t, row),)*
                    _ => unreachable!("tile of {rows} rows x {blocks} blocks"),
                }
            };
        }
        run!(1 2 3 4 5 6);
        row += rows;
    }
}

#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
unsafe fn rows_x_blocks<const R: usize, const B: usize>(t: &Tile, row0: usize) {
    const { assert!(R <= ROWS && B <= PANEL_BLOCKS) };
    let k4 = t.k4();
    let a: [*const u8; R] = std::array::from_fn(|r| t.row_data(row0 + r));
    let mut w = t.panel_data();
    let mut acc = [[_mm512_setzero_si512(); B]; R];
    for g in 0..k4 {
        let wv: [__m512i; B] = std::array::from_fn(|b| _mm512_loadu_si512(w.add(b * BLOCK * 4) as *const __m512i));
        for r in 0..R {
            let av = _mm512_set1_epi32((a[r].add(g * 4) as *const i32).read_unaligned());
            for b in 0..B {
                acc[r][b] = _mm512_dpbusd_epi32(acc[r][b], av, wv[b]);
            }
        }
        w = w.add(B * BLOCK * 4);
    }
    let (c0, _) = t.panel_channels();
    let (row_scales, scales, offsets, bias) = t.scales();
    for r in 0..R {
        let out = t.out_row(row0 + r);
        let row_scale = _mm512_set1_ps(row_scales[row0 + r]);
        for b in 0..B {
            let c = c0 + b * BLOCK;
            // the per-channel arrays are padded to whole blocks; the output row is not
            let valid = (t.n() - c).min(BLOCK);
            let mask: __mmask16 = if valid == BLOCK { !0 } else { (1u16 << valid) - 1 };
            let sum = _mm512_sub_epi32(acc[r][b], _mm512_loadu_si512(offsets.as_ptr().add(c) as *const __m512i));
            let scale = _mm512_mul_ps(_mm512_loadu_ps(scales.as_ptr().add(c)), row_scale);
            let y = _mm512_fmadd_ps(_mm512_cvtepi32_ps(sum), scale, _mm512_loadu_ps(bias.as_ptr().add(c)));
            _mm512_mask_storeu_ps(out.add(c), mask, y);
        }
    }
}
