//! Dual-Frequency Viewpoint Scheduling (§3.3): which frame interval a training clip uses at step t.
//!
//! - Overlap curriculum: `g_overlap(t) = min(g_curr(t), g_max)`, where `g_curr(t)` is the largest interval whose
//!   overlap score exceeds the threshold τ(t) (the rule is `train::overlap`'s, on the scene's DINOv2 scores).
//!   τ is annealed **linearly over the whole run** from 1.0 to 0.75 (the paper gives the end points only): τ(t) =
//!   1 − 0.25·t/(T−1). An interval is at least 1.
//! - Replay: in the second half of training (t ≥ T/2), with probability 0.5 the interval is `g_small ~ U{6..10}`.
//! - With the curriculum off, the interval is `g_max` throughout (the "original sampler"); with replay off there
//!   is no replay branch. Both switches exist for the ablations of Table 4.

use rand::Rng;
use serde::Serialize;

#[derive(Clone, Debug, PartialEq)]
pub struct ViewpointSchedule {
    pub curriculum: bool,
    pub threshold_start: f64,
    pub threshold_end: f64,
    pub g_max: usize,
    pub replay: bool,
    pub replay_probability: f64,
    /// inclusive range of the replayed interval
    pub replay_interval: (usize, usize),
    /// fraction of the run after which replay starts
    pub replay_from: f64,
}

impl Default for ViewpointSchedule {
    fn default() -> Self {
        Self {
            curriculum: true,
            threshold_start: 1.0,
            threshold_end: 0.75,
            g_max: 15,
            replay: true,
            replay_probability: 0.5,
            replay_interval: (6, 10),
            replay_from: 0.5,
        }
    }
}

/// Where an interval came from (logged with every step).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum IntervalSource {
    Curriculum,
    Replay,
    Fixed,
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct IntervalChoice {
    pub interval: usize,
    pub source: IntervalSource,
    /// τ(t) (the curriculum's threshold, also when replay was drawn)
    pub threshold: f64,
}

impl ViewpointSchedule {
    /// τ(t) for step `step` of `total`.
    pub fn threshold(&self, step: usize, total: usize) -> f64 {
        let progress = if total > 1 { (step as f64 / (total - 1) as f64).min(1.0) } else { 1.0 };
        self.threshold_start + (self.threshold_end - self.threshold_start) * progress
    }

    /// The interval of step `step` of `total`. `g_curr(τ)` gives the scene's largest interval with overlap above τ;
    /// `rng` draws the replay branch (one Bernoulli and, when taken, one uniform draw).
    pub fn choose(&self, step: usize, total: usize, g_curr: impl Fn(f64) -> usize, rng: &mut impl Rng) -> IntervalChoice {
        let threshold = self.threshold(step, total);
        let in_replay_phase = self.replay && (step as f64) >= self.replay_from * total as f64;
        if in_replay_phase && rng.random_bool(self.replay_probability) {
            let (lo, hi) = self.replay_interval;
            return IntervalChoice { interval: rng.random_range(lo..=hi), source: IntervalSource::Replay, threshold };
        }
        if !self.curriculum {
            return IntervalChoice { interval: self.g_max.max(1), source: IntervalSource::Fixed, threshold };
        }
        let interval = g_curr(threshold).clamp(1, self.g_max.max(1));
        IntervalChoice { interval, source: IntervalSource::Curriculum, threshold }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{rngs::StdRng, SeedableRng};

    /// A scene whose overlap falls by 0.02 per frame of distance: g_curr(τ) = largest g with 1 − 0.02g > τ.
    fn g_curr(tau: f64) -> usize {
        (1..200).take_while(|&g| 1.0 - 0.02 * g as f64 > tau).last().unwrap_or(0)
    }

    #[test]
    fn curriculum_grows_to_g_max_and_replay_follows_its_rules() {
        let s = ViewpointSchedule::default();
        let total = 4000;
        let mut rng = StdRng::seed_from_u64(7);
        let picks: Vec<IntervalChoice> = (0..total).map(|t| s.choose(t, total, g_curr, &mut rng)).collect();
        // the first half is curriculum only, non-decreasing, starting at 1
        let first: Vec<usize> = picks[..total / 2].iter().map(|p| p.interval).collect();
        assert!(picks[..total / 2].iter().all(|p| p.source == IntervalSource::Curriculum));
        assert_eq!(first[0], 1);
        assert!(first.windows(2).all(|w| w[0] <= w[1]));
        // τ ends at 0.75: g_curr = 12 (< g_max), so the curriculum tops out at 12; with g_max = 10 it is clipped
        let last_curr = picks.iter().rev().find(|p| p.source == IntervalSource::Curriculum).unwrap();
        assert_eq!(last_curr.interval, 12);
        let clipped = ViewpointSchedule { g_max: 10, ..s.clone() }.choose(total - 1, total, g_curr, &mut rng);
        assert!(clipped.interval <= 10);
        // replay: about half the second-half steps (binomial, n = 2000: 4 sigma is ±90), uniform over 6..=10
        let second = &picks[total / 2..];
        let replays: Vec<usize> = second.iter().filter(|p| p.source == IntervalSource::Replay).map(|p| p.interval).collect();
        assert!((replays.len() as i64 - 1000).abs() < 90, "{} replays of 2000", replays.len());
        for g in 6..=10 {
            let n = replays.iter().filter(|&&x| x == g).count() as f64;
            let expected = replays.len() as f64 / 5.0;
            assert!((n - expected).abs() < 4.0 * (expected * 0.8).sqrt(), "interval {g}: {n} of {}", replays.len());
        }
        assert!(replays.iter().all(|g| (6..=10).contains(g)));
    }

    #[test]
    fn switches_turn_each_branch_off() {
        let mut rng = StdRng::seed_from_u64(1);
        let no_replay = ViewpointSchedule { replay: false, ..Default::default() };
        assert!((0..1000).all(|t| no_replay.choose(t, 1000, g_curr, &mut rng).source == IntervalSource::Curriculum));
        let fixed = ViewpointSchedule { curriculum: false, replay: false, ..Default::default() };
        assert!((0..100).all(|t| fixed.choose(t, 100, g_curr, &mut rng).interval == 15));
        assert_eq!(ViewpointSchedule::default().threshold(0, 10), 1.0);
        assert_eq!(ViewpointSchedule::default().threshold(9, 10), 0.75);
    }
}
