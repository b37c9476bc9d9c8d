//! numpy's `Generator(PCG64(SeedSequence(seed)))`, exactly: the seeding hash, the PCG64
//! XSL-RR stream, the buffered 32-bit draws and the two draw functions highway-env's reset
//! uses (`uniform`, `choice(n)`). Spec section 13.

const INIT_A: u32 = 0x43b0_d7e5;
const MULT_A: u32 = 0x931e_8875;
const INIT_B: u32 = 0x8b51_f9dd;
const MULT_B: u32 = 0x58f3_8ded;
const MIX_MULT_L: u32 = 0xca01_f9dd;
const MIX_MULT_R: u32 = 0x4973_f715;
const XSHIFT: u32 = 16;
const POOL_SIZE: usize = 4;
const PCG_MULT: u128 = 0x2360_ED05_1FC6_5DA4_4385_DF64_9FCC_F645;

/// The hash that feeds one entropy word into the pool; `hash_const` evolves per call.
fn hashmix(value: u32, hash_const: &mut u32) -> u32 {
    let mut v = value ^ *hash_const;
    *hash_const = hash_const.wrapping_mul(MULT_A);
    v = v.wrapping_mul(*hash_const);
    v ^ (v >> XSHIFT)
}

fn mix(x: u32, y: u32) -> u32 {
    let r = MIX_MULT_L
        .wrapping_mul(x)
        .wrapping_sub(MIX_MULT_R.wrapping_mul(y));
    r ^ (r >> XSHIFT)
}

/// numpy's `SeedSequence(seed)` for a non-negative integer seed and no spawn key.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SeedSequence {
    pool: [u32; POOL_SIZE],
}

impl SeedSequence {
    pub fn new(seed: u64) -> Self {
        // Little-endian 32-bit words; zero is one word, not none.
        let entropy: Vec<u32> = if seed >> 32 == 0 {
            vec![seed as u32]
        } else {
            vec![seed as u32, (seed >> 32) as u32]
        };
        let mut hc = INIT_A;
        let mut pool = [0u32; POOL_SIZE];
        for (i, slot) in pool.iter_mut().enumerate() {
            *slot = hashmix(entropy.get(i).copied().unwrap_or(0), &mut hc);
        }
        for src in 0..POOL_SIZE {
            for dst in 0..POOL_SIZE {
                if src != dst {
                    pool[dst] = mix(pool[dst], hashmix(pool[src], &mut hc));
                }
            }
        }
        // Seeds of at most 64 bits never exceed the pool, so no words are left to mix in.
        Self { pool }
    }

    /// `generate_state(n, uint64)`: 2n 32-bit words, paired little-endian.
    pub fn generate_state_u64(&self, n: usize) -> Vec<u64> {
        let mut hc = INIT_B;
        let words: Vec<u32> = (0..2 * n)
            .map(|i| {
                let mut v = self.pool[i % POOL_SIZE] ^ hc;
                hc = hc.wrapping_mul(MULT_B);
                v = v.wrapping_mul(hc);
                v ^ (v >> XSHIFT)
            })
            .collect();
        words
            .chunks(2)
            .map(|w| w[0] as u64 | (w[1] as u64) << 32)
            .collect()
    }
}

/// numpy's PCG64 bit generator (128-bit LCG, XSL-RR output) with its 32-bit buffer.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Pcg64 {
    pub state: u128,
    pub inc: u128,
    /// The high half of the last 64-bit output, kept for the next 32-bit draw.
    buffered_u32: Option<u32>,
}

impl Pcg64 {
    /// `Generator(PCG64(SeedSequence(seed)))`, as gymnasium's `reset(seed=...)` makes it.
    pub fn from_seed(seed: u64) -> Self {
        let w = SeedSequence::new(seed).generate_state_u64(4);
        let initstate = (w[0] as u128) << 64 | w[1] as u128;
        let initseq = (w[2] as u128) << 64 | w[3] as u128;
        let mut g = Self {
            state: 0,
            inc: initseq << 1 | 1,
            buffered_u32: None,
        };
        g.step();
        g.state = g.state.wrapping_add(initstate);
        g.step();
        g
    }

    fn step(&mut self) {
        self.state = self.state.wrapping_mul(PCG_MULT).wrapping_add(self.inc);
    }

    pub fn next_u64(&mut self) -> u64 {
        self.step();
        let hi = (self.state >> 64) as u64;
        let lo = self.state as u64;
        (hi ^ lo).rotate_right((hi >> 58) as u32)
    }

    pub fn next_u32(&mut self) -> u32 {
        if let Some(b) = self.buffered_u32.take() {
            return b;
        }
        let v = self.next_u64();
        self.buffered_u32 = Some((v >> 32) as u32);
        v as u32
    }

    /// `next_double`: 53 random bits in [0, 1).
    pub fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / 9_007_199_254_740_992.0)
    }

    /// `Generator.uniform(low, high)`.
    pub fn uniform(&mut self, low: f64, high: f64) -> f64 {
        low + (high - low) * self.next_f64()
    }

    /// `Generator.choice(n)` = `integers(0, n)`: Lemire's method on 32-bit draws. `n == 1`
    /// draws nothing. `n` must be in 1..=2^32.
    pub fn choice(&mut self, n: u64) -> u64 {
        assert!((1..=1 << 32).contains(&n), "choice({n}) out of range");
        if n == 1 {
            return 0;
        }
        if n == 1 << 32 {
            return self.next_u32() as u64;
        }
        let mut m = self.next_u32() as u64 * n;
        let mut low = m as u32 as u64;
        if low < n {
            let threshold = ((1u64 << 32) - n) % n;
            while low < threshold {
                m = self.next_u32() as u64 * n;
                low = m as u32 as u64;
            }
        }
        m >> 32
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    // Values from the golden trace highway-v0_default_seed0.json (`rng` block).
    #[test]
    fn seed0_matches_numpy_state_and_outputs() {
        let g = Pcg64::from_seed(0);
        assert_eq!(g.state, 35399562948360463058890781895381311971);
        assert_eq!(g.inc, 87136372517582989555478159403783844777);
        let mut g = g;
        let got: Vec<u64> = (0..4).map(|_| g.next_u64()).collect();
        assert_eq!(
            got,
            [
                11749869230777074271,
                4976686463289251617,
                755828109848996024,
                304881062738325533
            ]
        );
    }

    #[test]
    fn seed0_reset_draws_match_numpy() {
        // First draws of highway-v0 seed 0's reset: choice(4), uniform(0.9, 1.1), then one
        // IDM vehicle's choice(4), uniform(21, 24), uniform(0.9, 1.1), uniform(3.5, 4.5).
        let mut g = Pcg64::from_seed(0);
        assert_eq!(g.choice(4), 3);
        assert_eq!(g.uniform(0.9, 1.1), 0.9539573427527741);
        assert_eq!(g.choice(1), 0);
        assert_eq!(g.choice(4), 2);
        assert_eq!(g.uniform(21.0, 24.0), 21.122920571808585);
        assert_eq!(g.uniform(0.9, 1.1), 0.9033055271057059);
        assert_eq!(g.uniform(3.5, 4.5), 4.313270239200272);
        assert_eq!(g.choice(4), 2);
        assert_eq!(g.uniform(21.0, 24.0), 22.81990732730154);
    }

    #[test]
    fn u32_draws_use_low_half_then_buffered_high_half() {
        let mut a = Pcg64::from_seed(7);
        let mut b = a.clone();
        let v = b.next_u64();
        assert_eq!(a.next_u32(), v as u32);
        assert_eq!(a.next_u32(), (v >> 32) as u32);
        // A double in between does not touch the buffer.
        let mut c = Pcg64::from_seed(7);
        c.next_u32();
        c.next_f64();
        assert_eq!(c.next_u32(), (v >> 32) as u32);
    }

    #[test]
    fn large_seed_uses_two_words() {
        assert_ne!(SeedSequence::new(1 << 32), SeedSequence::new(0));
        assert_ne!(SeedSequence::new(1 << 32), SeedSequence::new(1));
    }
}
