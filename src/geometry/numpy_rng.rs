//! A bit-exact port of `numpy.random.default_rng(seed)` (SeedSequence + PCG64) and of
//! `Generator.choice(n, size, replace=False)`.
//!
//! The reference's pose alignment (`utils/pose_align.py: _ransac_align_sim3`) draws its
//! RANSAC subsets with `np.random.default_rng(42).choice(...)`; reproducing the stream makes
//! the Rust alignment pick the same subsets, so it returns the same Sim(3).

use anyhow::{ensure, Result};

const MULT_A: u32 = 0x931e_8875;
const INIT_A: u32 = 0x43b0_d7e5;
const INIT_B: u32 = 0x8b51_f9dd;
const MULT_B: u32 = 0x58f3_8ded;
const MIX_MULT_L: u32 = 0xca01_f9dd;
const MIX_MULT_R: u32 = 0x4973_f715;
const POOL_SIZE: usize = 4;
const PCG_MULT: u128 = 0x2360_ed05_1fc6_5da4_4385_df64_9fcc_f645;

fn hashmix(value: u32, hash_const: &mut u32) -> u32 {
    let mut v = value ^ *hash_const;
    *hash_const = hash_const.wrapping_mul(MULT_A);
    v = v.wrapping_mul(*hash_const);
    v ^ (v >> 16)
}

fn mix(x: u32, y: u32) -> u32 {
    let r = MIX_MULT_L.wrapping_mul(x).wrapping_sub(MIX_MULT_R.wrapping_mul(y));
    r ^ (r >> 16)
}

/// numpy's `SeedSequence(seed).generate_state(n_words, uint64)` for a non-negative integer seed.
fn seed_sequence_u64(seed: u64, n_words: usize) -> Vec<u64> {
    // The integer seed as little-endian 32-bit words (numpy drops leading zero words, keeps one).
    let mut entropy = vec![seed as u32];
    if seed >> 32 != 0 {
        entropy.push((seed >> 32) as u32);
    }
    let mut hash_const = INIT_A;
    let mut pool = [0u32; POOL_SIZE];
    for (i, slot) in pool.iter_mut().enumerate() {
        *slot = hashmix(entropy.get(i).copied().unwrap_or(0), &mut hash_const);
    }
    for src in 0..POOL_SIZE {
        for dst in 0..POOL_SIZE {
            if src != dst {
                let h = hashmix(pool[src], &mut hash_const);
                pool[dst] = mix(pool[dst], h);
            }
        }
    }
    for &e in entropy.iter().skip(POOL_SIZE) {
        for slot in pool.iter_mut() {
            let h = hashmix(e, &mut hash_const);
            *slot = mix(*slot, h);
        }
    }
    let mut hash_const = INIT_B;
    let words: Vec<u32> = (0..2 * n_words)
        .map(|i| {
            let mut v = pool[i % POOL_SIZE] ^ hash_const;
            hash_const = hash_const.wrapping_mul(MULT_B);
            v = v.wrapping_mul(hash_const);
            v ^ (v >> 16)
        })
        .collect();
    words
        .chunks(2)
        .map(|c| c[0] as u64 | ((c[1] as u64) << 32))
        .collect()
}

/// numpy's PCG64 (XSL-RR 128/64) with its buffered 32-bit draws.
#[derive(Clone, Debug)]
pub struct NumpyPcg64 {
    state: u128,
    inc: u128,
    buffered_u32: Option<u32>,
}

impl NumpyPcg64 {
    /// The bit generator of `np.random.default_rng(seed)`.
    pub fn from_seed(seed: u64) -> Self {
        let v = seed_sequence_u64(seed, 4);
        let init_state = ((v[0] as u128) << 64) | v[1] as u128;
        let init_seq = ((v[2] as u128) << 64) | v[3] as u128;
        let mut rng = NumpyPcg64 { state: 0, inc: (init_seq << 1) | 1, buffered_u32: None };
        rng.step();
        rng.state = rng.state.wrapping_add(init_state);
        rng.step();
        rng
    }

    fn step(&mut self) {
        self.state = self.state.wrapping_mul(PCG_MULT).wrapping_add(self.inc);
    }

    /// `next_uint64` (numpy's `random_raw`).
    pub fn next_u64(&mut self) -> u64 {
        self.step();
        let s = self.state;
        let x = ((s >> 64) as u64) ^ (s as u64);
        x.rotate_right((s >> 122) as u32)
    }

    /// `next_uint32`: the low half of a 64-bit draw, then its high half.
    pub fn next_u32(&mut self) -> u32 {
        if let Some(v) = self.buffered_u32.take() {
            return v;
        }
        let next = self.next_u64();
        self.buffered_u32 = Some((next >> 32) as u32);
        next as u32
    }

    /// `random_interval(max)`: uniform in [0, max] by masked rejection.
    fn random_interval(&mut self, max: u64) -> u64 {
        if max == 0 {
            return 0;
        }
        let mut mask = max;
        for shift in [1, 2, 4, 8, 16, 32] {
            mask |= mask >> shift;
        }
        if max <= u32::MAX as u64 {
            loop {
                let v = (self.next_u32() as u64) & mask;
                if v <= max {
                    return v;
                }
            }
        }
        loop {
            let v = self.next_u64() & mask;
            if v <= max {
                return v;
            }
        }
    }

    /// Uniform integer in [0, n) (n >= 1), by masked rejection.
    pub fn next_bounded(&mut self, n: usize) -> usize {
        self.random_interval(n.saturating_sub(1) as u64) as usize
    }

    /// `random_bounded_uint64(0, rng, use_masked=False)` for rng < 2^32 - 1 (Lemire).
    fn bounded_lemire_u32(&mut self, rng: u32) -> u64 {
        if rng == 0 {
            return 0;
        }
        let rng_excl = rng as u64 + 1;
        let mut m = self.next_u32() as u64 * rng_excl;
        let mut leftover = m & 0xffff_ffff;
        if leftover < rng_excl {
            let threshold = (u32::MAX - rng) as u64 % rng_excl;
            while leftover < threshold {
                m = self.next_u32() as u64 * rng_excl;
                leftover = m & 0xffff_ffff;
            }
        }
        m >> 32
    }

    /// numpy `_shuffle_int(n, first, data)`: swaps i = n-1 … first with
    /// j = random_bounded_uint64(0, i) (Lemire).
    fn shuffle_tail(&mut self, data: &mut [u64], first: usize) {
        for i in (first..data.len()).rev() {
            let j = self.bounded_lemire_u32(i as u32) as usize;
            data.swap(i, j);
        }
    }

    /// `Generator.choice(pop_size, size, replace=False, shuffle=True)`.
    pub fn choice_without_replacement(&mut self, pop_size: usize, size: usize) -> Result<Vec<usize>> {
        ensure!(size <= pop_size, "choice: cannot take {size} of {pop_size} without replacement");
        ensure!(
            (pop_size as u64) < u32::MAX as u64,
            "choice: population {pop_size} is beyond the port's 32-bit range"
        );
        if size == 0 {
            return Ok(Vec::new());
        }
        if pop_size > 10_000 && size > pop_size / 50 {
            // Tail shuffle of an arange.
            let mut idx: Vec<u64> = (0..pop_size as u64).collect();
            self.shuffle_tail(&mut idx, (pop_size - size).max(1));
            return Ok(idx[pop_size - size..].iter().map(|&v| v as usize).collect());
        }
        // Floyd's algorithm with numpy's open-addressing hash set, then a full shuffle.
        let set_size = (1.2 * size as f64) as u64;
        let mut mask = set_size;
        for shift in [1, 2, 4, 8, 16, 32] {
            mask |= mask >> shift;
        }
        let mut hash_set = vec![u64::MAX; (mask + 1) as usize];
        let mut idx = vec![0u64; size];
        for j in (pop_size - size)..pop_size {
            let val = self.bounded_lemire_u32(j as u32);
            let mut loc = (val & mask) as usize;
            while hash_set[loc] != u64::MAX && hash_set[loc] != val {
                loc = (loc + 1) & mask as usize;
            }
            let out = &mut idx[j - (pop_size - size)];
            if hash_set[loc] == u64::MAX {
                hash_set[loc] = val;
                *out = val;
            } else {
                let mut loc = (j as u64 & mask) as usize;
                while hash_set[loc] != u64::MAX {
                    loc = (loc + 1) & mask as usize;
                }
                hash_set[loc] = j as u64;
                *out = j as u64;
            }
        }
        self.shuffle_tail(&mut idx, 1);
        Ok(idx.into_iter().map(|v| v as usize).collect())
    }
}
