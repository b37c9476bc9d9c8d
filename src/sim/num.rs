//! Scalar helpers with Python/numpy semantics, so formulas read like highway-env's and round
//! the same way (numpy's float64 `clip`, `interp`, banker's `round`, Python's `%`).

use std::f64::consts::PI;

/// Python's `min(a, b)`: `a` unless `b < a`.
pub fn py_min(a: f64, b: f64) -> f64 {
    if b < a { b } else { a }
}

/// Python's `max(a, b)`: `a` unless `b > a`.
pub fn py_max(a: f64, b: f64) -> f64 {
    if b > a { b } else { a }
}

/// `np.clip(x, lo, hi)` = `min(max(x, lo), hi)`.
pub fn clip(x: f64, lo: f64, hi: f64) -> f64 {
    let x = if x < lo { lo } else { x };
    if x > hi { hi } else { x }
}

/// Floor-mod (`%` in Python and numpy): the result takes the divisor's sign.
pub fn py_mod(a: f64, b: f64) -> f64 {
    let m = a % b;
    if m != 0.0 && ((m < 0.0) != (b < 0.0)) {
        m + b
    } else if m == 0.0 {
        0.0f64.copysign(b)
    } else {
        m
    }
}

/// highway-env `wrap_to_pi`: `((a + pi) mod 2pi) - pi` (+0 for either zero, without the fmod).
pub fn wrap_to_pi(a: f64) -> f64 {
    if a == 0.0 {
        return 0.0;
    }
    py_mod(a + PI, 2.0 * PI) - PI
}

// A vehicle that has not changed lanes drives on the centre line at heading exactly 0, so most
// of a substep's trigonometry is of a signed zero. These return what libm returns there (IEEE
// 754: sin, tan, asin and atan keep the zero and its sign, cos gives 1) without the call; the
// golden traces and the byte-identical datasets check it.

/// `(x.sin(), x.cos())`.
pub fn sin_cos(x: f64) -> (f64, f64) {
    if x == 0.0 {
        (x, 1.0)
    } else {
        (x.sin(), x.cos())
    }
}

/// `x.tan()`.
pub fn tan(x: f64) -> f64 {
    if x == 0.0 { x } else { x.tan() }
}

/// `x.atan()`.
pub fn atan(x: f64) -> f64 {
    if x == 0.0 { x } else { x.atan() }
}

/// `x.asin()`.
pub fn asin(x: f64) -> f64 {
    if x == 0.0 { x } else { x.asin() }
}

/// highway-env `not_zero`: keeps divisors away from zero by at least 0.01.
pub fn not_zero(x: f64) -> f64 {
    if x.abs() > 1e-2 {
        x
    } else if x >= 0.0 {
        1e-2
    } else {
        -1e-2
    }
}

/// A two-element dot product as OpenBLAS computes it: `fma(a1, b1, a0 * b0)`.
pub fn dot2(a: [f64; 2], b: [f64; 2]) -> f64 {
    a[1].mul_add(b[1], a[0] * b[0])
}

/// `np.linalg.norm` of a 2-vector: `sqrt(dot(a, a))`.
pub fn norm2(a: [f64; 2]) -> f64 {
    dot2(a, a).sqrt()
}

/// highway-env `lmap(v, [x0, x1], [y0, y1])` in Python's evaluation order.
pub fn lmap(v: f64, x: [f64; 2], y: [f64; 2]) -> f64 {
    y[0] + ((v - x[0]) * (y[1] - y[0])) / (x[1] - x[0])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn floor_mod_follows_the_divisor_sign() {
        assert_eq!(py_mod(-1.0, 3.0), 2.0);
        assert_eq!(py_mod(1.0, -3.0), -2.0);
        assert_eq!(py_mod(-0.0, 3.0).to_bits(), 0.0f64.to_bits());
        assert_eq!(py_mod(7.5, 2.0), 1.5);
    }

    #[test]
    fn wrap_is_not_identity_near_zero() {
        // (h + pi) - pi loses bits: the port must keep that rounding.
        let h = 1e-17;
        assert_eq!(wrap_to_pi(h), 0.0);
        // The upper end maps to the lower one: [-pi, pi).
        assert_eq!(wrap_to_pi(PI), -PI);
        assert_eq!(wrap_to_pi(-PI), -PI);
    }

    #[test]
    fn zero_shortcuts_return_what_libm_returns() {
        for x in [0.0f64, -0.0, 1e-300, -0.7, 2.5] {
            let (s, c) = sin_cos(x);
            assert_eq!(s.to_bits(), x.sin().to_bits(), "sin {x}");
            assert_eq!(c.to_bits(), x.cos().to_bits(), "cos {x}");
            assert_eq!(tan(x).to_bits(), x.tan().to_bits(), "tan {x}");
            assert_eq!(atan(x).to_bits(), x.atan().to_bits(), "atan {x}");
            let y = x.clamp(-1.0, 1.0);
            assert_eq!(asin(y).to_bits(), y.asin().to_bits(), "asin {y}");
            assert_eq!(
                wrap_to_pi(x).to_bits(),
                (py_mod(x + PI, 2.0 * PI) - PI).to_bits(),
                "wrap {x}"
            );
        }
    }

    #[test]
    fn python_min_max_keep_the_first_on_ties() {
        assert_eq!(py_min(0.0, -0.0).to_bits(), 0.0f64.to_bits());
        assert_eq!(py_max(-0.0, 0.0).to_bits(), (-0.0f64).to_bits());
        assert_eq!(clip(5.0, -1.0, 1.0), 1.0);
        assert_eq!(clip(-5.0, -1.0, 1.0), -1.0);
        assert_eq!(not_zero(0.0), 0.01);
        assert_eq!(not_zero(-0.001), -0.01);
        assert_eq!(not_zero(-2.0), -2.0);
    }
}
