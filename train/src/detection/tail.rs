//! The upper tail of a detector's healthy scores, fitted to per-flight maxima
//! so that a threshold can be set for a false-alarm *rate* the calibration
//! hours are too few to show (issue 5).
//!
//! The LSTM's healthy log-odds have a heavy tail: the largest of 2.1
//! calibration hours (8.60) was beaten about once per healthy hour in the
//! evaluation, and 3.4 other hours had a largest of only 6.16. A threshold at
//! the in-sample maximum is a threshold at a rate of about one per
//! calibration set. This module models the exceedances of a level `x` as a
//! Poisson process in flight time with rate `λ(x) = exp(−(x − a)/β)` per hour
//! (the Gumbel domain: exponential-like tails), so the maximum `M` of a flight
//! of `d` hours has `P(M ≤ x) = exp(−d·λ(x))`. Only the upper quarter of the
//! flights' maxima is fitted (censored at their upper quartile `u`: a flight
//! whose maximum is below `u` says only `M < u`), so the bulk — quiet hovers,
//! whose scores follow another law — does not bend the tail; their hours
//! still count as exposure, so the rate is per hour of the whole mix. `a` has a closed form given `β`, and `β` is found
//! by golden-section search of the profile likelihood. The threshold for a
//! target rate `r` is then `a + β·ln(1/r)`.
//!
//! Written by hand: the fit is 40 lines of closed-form likelihood with
//! censoring and unequal exposure, which the statistics crates on offer do
//! not provide together.

use serde::Serialize;

/// Fewest flights above the censoring level for a fit.
const MIN_EXCEEDANCES: usize = 10;

/// The false-alarm rate calibration sets thresholds for by default: one per
/// 100 flight-hours, the detection issues' goal.
pub const DEFAULT_RATE_PER_H: f64 = 0.01;

/// The `--tail-rate-per-h` argument as the rate `choose` takes: `None` for 0
/// (off), an error for a negative or non-finite rate.
pub fn rate_arg(per_h: f64) -> anyhow::Result<Option<f64>> {
    anyhow::ensure!(
        per_h.is_finite() && per_h >= 0.0,
        "--tail-rate-per-h must be a rate ≥ 0 per flight-hour (0: off), got {per_h}"
    );
    Ok((per_h > 0.0).then_some(per_h))
}

/// A fitted exceedance-rate tail.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Tail {
    /// Location `a`: the level exceeded once per hour.
    pub location: f64,
    /// Scale `β`: the level rises by `β` per factor e fewer exceedances.
    pub scale: f64,
    /// Censoring level `u` (upper quartile of the flights' maxima).
    pub censor: f64,
    /// Flights whose maximum reached `u`.
    pub exceedances: usize,
}

impl Tail {
    /// Fit to `(maximum, hours)` per flight; flights with no healthy time or
    /// no finite maximum are left out. `None` with fewer than
    /// [`MIN_EXCEEDANCES`] flights at or above the upper quartile.
    pub fn fit(flights: &[(f64, f64)]) -> Option<Tail> {
        let f: Vec<(f64, f64)> = flights
            .iter()
            .copied()
            .filter(|&(m, d)| m.is_finite() && d > 0.0 && d.is_finite())
            .collect();
        let mut sorted: Vec<f64> = f.iter().map(|p| p.0).collect();
        sorted.sort_by(f64::total_cmp);
        let u = *sorted.get(sorted.len() * 3 / 4)?;
        let exc: Vec<(f64, f64)> = f.iter().copied().filter(|p| p.0 >= u).collect();
        let cens_exposure: f64 = f.iter().filter(|p| p.0 < u).map(|p| p.1).sum();
        let n = exc.len();
        let spread = exc.iter().map(|p| p.0).fold(f64::NEG_INFINITY, f64::max) - u;
        if n < MIN_EXCEEDANCES || spread <= 0.0 {
            return None;
        }
        // a(β) in closed form, from ∂ℓ/∂a = 0: e^{a/β}·S(β) = n.
        let location = |b: f64| -> f64 {
            let terms = exc
                .iter()
                .map(|&(m, d)| d.ln() - m / b)
                .chain((cens_exposure > 0.0).then(|| cens_exposure.ln() - u / b));
            b * ((n as f64).ln() - log_sum_exp(terms))
        };
        // Profile log-likelihood (constants dropped).
        let ll = |b: f64| -> f64 {
            let a = location(b);
            -(n as f64) * b.ln() - exc.iter().map(|&(m, _)| (m - a) / b).sum::<f64>()
        };
        let (mut lo, mut hi) = ((spread * 1e-3).ln(), (spread * 10.0).ln());
        let g = 0.5 * (5f64.sqrt() - 1.0);
        for _ in 0..100 {
            let (x1, x2) = (hi - g * (hi - lo), lo + g * (hi - lo));
            if ll(x1.exp()) < ll(x2.exp()) {
                lo = x1;
            } else {
                hi = x2;
            }
        }
        let scale = (0.5 * (lo + hi)).exp();
        Some(Tail {
            location: location(scale),
            scale,
            censor: u,
            exceedances: n,
        })
    }

    /// Expected exceedances of `x` per flight-hour (valid at or above the censoring level).
    pub fn rate_per_h(&self, x: f64) -> f64 {
        (-(x - self.location) / self.scale).exp()
    }

    /// The level exceeded `rate_per_h` times per flight-hour.
    pub fn level(&self, rate_per_h: f64) -> f64 {
        self.location + self.scale * (1.0 / rate_per_h).ln()
    }
}

fn log_sum_exp(xs: impl Iterator<Item = f64> + Clone) -> f64 {
    let max = xs.clone().fold(f64::NEG_INFINITY, f64::max);
    max + xs.map(|x| (x - max).exp()).sum::<f64>().ln()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// Per-flight maxima drawn from the model itself: `x = a − β·ln(−ln U / d)`.
    fn sample(a: f64, b: f64, n: usize, seed: u64) -> Vec<(f64, f64)> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| {
                let d = rng.gen_range(0.004..0.02); // 15–72 s flights
                let u: f64 = rng.gen_range(1e-12..1.0);
                (a - b * (-u.ln() / d).ln(), d)
            })
            .collect()
    }

    #[test]
    fn the_fit_recovers_a_known_tail_and_its_levels() {
        let (a, b) = (4.0, 0.9);
        let flights = sample(a, b, 2000, 7);
        let t = Tail::fit(&flights).unwrap();
        assert!((t.location - a).abs() < 0.25, "{t:?}");
        assert!((t.scale - b).abs() < 0.1 * b, "{t:?}");
        // The 1-per-100-h level, against the truth a + β ln 100 = 8.14.
        let truth = a + b * 100f64.ln();
        assert!(
            (t.level(0.01) - truth).abs() < 0.6,
            "{} vs {truth}",
            t.level(0.01)
        );
        assert!((t.rate_per_h(t.level(0.01)) - 0.01).abs() < 1e-9);
    }

    #[test]
    fn the_rare_level_lies_beyond_what_the_calibration_hours_saw() {
        let flights = sample(2.0, 1.5, 400, 11);
        let hours: f64 = flights.iter().map(|f| f.1).sum();
        let seen = flights.iter().map(|f| f.0).fold(f64::NEG_INFINITY, f64::max);
        let t = Tail::fit(&flights).unwrap();
        // A rate 30× rarer than once per calibration set sits above its maximum.
        assert!(t.level(1.0 / (30.0 * hours)) > seen, "{t:?} seen {seen}");
        // Its own maximum is exceeded about once per calibration set.
        let expected = t.rate_per_h(seen) * hours;
        assert!((0.1..10.0).contains(&expected), "{expected}");
    }

    #[test]
    fn a_bulk_of_quiet_flights_does_not_bend_the_tail() {
        // Half the flights hover quietly at scores far below the tail's.
        let mut flights = sample(4.0, 0.9, 1000, 3);
        let quiet = sample(-20.0, 0.1, 1000, 4);
        flights.extend(quiet);
        let t = Tail::fit(&flights).unwrap();
        let truth = 4.0 + 0.9 * 100f64.ln();
        // The quiet flights add exposure without exceedances: twice the hours
        // for the same exceedances halve the rate, the level drops by β ln 2.
        let mixed = truth - 0.9 * 2f64.ln();
        assert!(
            (t.level(0.01) - mixed).abs() < 0.6,
            "{} vs {mixed}",
            t.level(0.01)
        );
    }

    #[test]
    fn the_rate_argument_is_off_at_zero_and_refused_below() {
        assert_eq!(rate_arg(0.01).unwrap(), Some(0.01));
        assert_eq!(rate_arg(0.0).unwrap(), None);
        for bad in [-0.5, f64::NAN, f64::INFINITY] {
            let err = rate_arg(bad).unwrap_err().to_string();
            assert!(err.contains("--tail-rate-per-h"), "{err}");
        }
    }

    #[test]
    fn too_few_flights_or_no_spread_fit_nothing() {
        assert_eq!(Tail::fit(&sample(1.0, 1.0, 30, 1)), None);
        assert_eq!(Tail::fit(&[(3.0, 0.01); 100]), None);
        assert_eq!(Tail::fit(&[(f64::NEG_INFINITY, 0.01); 100]), None);
        assert_eq!(Tail::fit(&[]), None);
    }
}
