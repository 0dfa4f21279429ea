//! Which frames each chunk of a streamed run holds, and which chunk speaks for each frame.
//!
//! Chunks of `chunk` frames start every `chunk − overlap` frames (DA3-Streaming's 120 / 60 by default). The last
//! chunk is moved back to end on the last frame, so every chunk is full-sized (the network sees as many views as
//! in every other chunk) and its overlap with the one before may be larger than `overlap`. A frame is owned by the
//! chunk where it is most central (the largest distance to either end of the chunk; the earlier chunk on a tie):
//! its camera, points and Gaussians come from there, so overlaps are never doubled.

use std::ops::Range;

use anyhow::{ensure, Result};

/// The chunk size and overlap of a streamed run.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ChunkShape {
    pub chunk: usize,
    pub overlap: usize,
}

impl Default for ChunkShape {
    fn default() -> Self {
        Self { chunk: 120, overlap: 60 }
    }
}

impl ChunkShape {
    /// Refuses shapes that cannot be stitched: a chunk needs two frames, and neighbours must share at least one
    /// frame but not all of them.
    pub fn validate(&self) -> Result<()> {
        ensure!(self.chunk >= 2, "--chunk {} is too small: a chunk needs at least 2 frames", self.chunk);
        ensure!(self.overlap >= 1, "--overlap 0 leaves neighbouring chunks nothing to be aligned on: use at least 1");
        ensure!(
            self.overlap < self.chunk,
            "--overlap {} must be smaller than --chunk {} (neighbouring chunks would be the same frames)",
            self.overlap,
            self.chunk
        );
        Ok(())
    }
}

/// The frame ranges of the chunks over `frames` frames (one chunk when they fit in one).
pub fn chunk_ranges(frames: usize, shape: ChunkShape) -> Result<Vec<Range<usize>>> {
    shape.validate()?;
    ensure!(frames > 0, "there are no frames to reconstruct");
    if frames <= shape.chunk {
        return Ok(vec![0..frames]);
    }
    let step = shape.chunk - shape.overlap;
    let mut out = Vec::new();
    let mut start = 0;
    loop {
        if start + shape.chunk >= frames {
            out.push(frames - shape.chunk..frames);
            break;
        }
        out.push(start..start + shape.chunk);
        start += step;
    }
    // the moved-back last chunk may now start at or before its predecessor's start: drop the predecessor then
    if out.len() >= 2 && out[out.len() - 1].start <= out[out.len() - 2].start {
        let last = out.pop().unwrap();
        *out.last_mut().unwrap() = last;
    }
    Ok(out)
}

/// How central `frame` is in `range`: its distance to the nearer end.
fn centrality(frame: usize, range: &Range<usize>) -> usize {
    (frame - range.start).min(range.end - 1 - frame)
}

/// For every frame, the chunk that owns it (the one where it is most central; the earlier one on a tie).
pub fn owners(frames: usize, ranges: &[Range<usize>]) -> Vec<usize> {
    (0..frames)
        .map(|f| {
            let mut best: Option<(usize, usize)> = None;
            for (c, r) in ranges.iter().enumerate().filter(|(_, r)| r.contains(&f)) {
                let score = centrality(f, r);
                if best.is_none_or(|(_, s)| score > s) {
                    best = Some((c, score));
                }
            }
            best.map(|(c, _)| c).expect("the chunks cover every frame")
        })
        .collect()
}

/// The frames two ranges share.
pub fn shared(a: &Range<usize>, b: &Range<usize>) -> Range<usize> {
    a.start.max(b.start)..a.end.min(b.end).max(a.start.max(b.start))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shape(chunk: usize, overlap: usize) -> ChunkShape {
        ChunkShape { chunk, overlap }
    }

    #[test]
    fn chunks_step_by_chunk_minus_overlap_and_the_last_ends_on_the_last_frame() {
        assert_eq!(chunk_ranges(10, shape(4, 2)).unwrap(), vec![0..4, 2..6, 4..8, 6..10]);
        // 11 frames: starts 0, 2, 4, 6 (6 + 4 < 11); the next would overrun, so the last chunk is 7..11
        assert_eq!(chunk_ranges(11, shape(4, 2)).unwrap(), vec![0..4, 2..6, 4..8, 6..10, 7..11]);
        assert_eq!(chunk_ranges(3, shape(4, 2)).unwrap(), vec![0..3]);
        assert_eq!(chunk_ranges(4, shape(4, 2)).unwrap(), vec![0..4]);
        assert_eq!(chunk_ranges(5, shape(4, 1)).unwrap(), vec![0..4, 1..5]);
        let long = chunk_ranges(1000, ChunkShape::default()).unwrap();
        assert_eq!(long.first(), Some(&(0..120)));
        assert_eq!(long.last(), Some(&(880..1000)));
        assert!(long.windows(2).all(|w| w[1].start > w[0].start && shared(&w[0], &w[1]).len() >= 60));
    }

    #[test]
    fn bad_shapes_are_refused_with_the_reason() {
        let msg = |s: ChunkShape| chunk_ranges(100, s).unwrap_err().to_string();
        assert!(msg(shape(1, 0)).contains("at least 2 frames"));
        assert!(msg(shape(10, 10)).contains("must be smaller than --chunk 10"));
        assert!(msg(shape(10, 12)).contains("must be smaller"));
        assert!(msg(shape(10, 0)).contains("--overlap 0"));
        assert!(chunk_ranges(0, shape(4, 2)).unwrap_err().to_string().contains("no frames"));
    }

    #[test]
    fn each_frame_is_owned_by_the_chunk_where_it_is_most_central() {
        let ranges = chunk_ranges(10, shape(4, 2)).unwrap(); // 0..4, 2..6, 4..8, 6..10
        // frame 2: centrality 1 in 0..4 and 0 in 2..6; frame 3: 0 in 0..4, 1 in 2..6
        assert_eq!(owners(10, &ranges), vec![0, 0, 0, 1, 1, 2, 2, 3, 3, 3]);
        let one = chunk_ranges(3, shape(4, 2)).unwrap();
        assert_eq!(owners(3, &one), vec![0, 0, 0]);
        assert_eq!(shared(&(0..4), &(2..6)), 2..4);
        assert!(shared(&(0..4), &(6..8)).is_empty());
    }
}
