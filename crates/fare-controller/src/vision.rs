//! Pixel statistics on `[0, 1]` views: the per-view MSE, its maximum over views (Eq. 4's
//! `d_i` and §III-C's `e_q`), and the reference observation `ō_t` (mean of the latest
//! real observations).

use crate::error::Error;
use crate::types::{Observation, View};

fn same_shape(a: &View, b: &View, field: &str) -> Result<(), Error> {
    if (a.width, a.height, a.channels) != (b.width, b.height, b.channels)
        || a.data.len() != b.data.len()
    {
        return Err(Error::ShapeMismatch {
            field: field.into(),
            left: a.shape_string(),
            right: b.shape_string(),
        });
    }
    Ok(())
}

/// `MSE(a, b) = mean over pixels and channels of (a - b)^2`, accumulated in `f64`.
pub fn mse(a: &View, b: &View) -> Result<f64, Error> {
    same_shape(a, b, "view")?;
    let sum: f64 = a
        .data
        .iter()
        .zip(&b.data)
        .map(|(x, y)| {
            let d = f64::from(*x) - f64::from(*y);
            d * d
        })
        .sum();
    Ok(sum / a.data.len() as f64)
}

/// `max_v MSE(a^v, b^v)`: Eq. 4 (`d_i` with `a = ō_t`, `b = o_{i+1}`) and the visual
/// discrepancy `e_q` (`a = o_t`, `b = ô_{t,1}`). Taking the maximum penalises a mismatch
/// in any single view.
pub fn max_view_mse(a: &Observation, b: &Observation) -> Result<f64, Error> {
    if a.views.len() != b.views.len() || a.views.is_empty() {
        return Err(Error::ViewCount {
            field: "observation.views".into(),
            expected: a.views.len(),
            got: b.views.len(),
        });
    }
    let mut worst = 0.0f64;
    for (i, (va, vb)) in a.views.iter().zip(&b.views).enumerate() {
        same_shape(va, vb, &format!("observation.views[{i}]"))?;
        worst = worst.max(mse(va, vb)?);
    }
    Ok(worst)
}

/// `ō_t`: the per-pixel mean of the given real observations (the paper averages the two
/// most recent). The mean is computed in `f64` and stored as `f32`.
pub fn mean_observation(observations: &[&Observation]) -> Result<Observation, Error> {
    let Some(first) = observations.first() else {
        return Err(Error::EmptyHistory {
            call: "mean_observation",
        });
    };
    let n = observations.len() as f64;
    let mut views = Vec::with_capacity(first.views.len());
    for (v, base) in first.views.iter().enumerate() {
        let mut acc = vec![0.0f64; base.data.len()];
        for obs in observations {
            let Some(view) = obs.views.get(v) else {
                return Err(Error::ViewCount {
                    field: "observation.views".into(),
                    expected: first.views.len(),
                    got: obs.views.len(),
                });
            };
            same_shape(base, view, &format!("observation.views[{v}]"))?;
            for (a, x) in acc.iter_mut().zip(&view.data) {
                *a += f64::from(*x);
            }
        }
        views.push(View {
            width: base.width,
            height: base.height,
            channels: base.channels,
            data: acc.into_iter().map(|a| (a / n) as f32).collect(),
        });
    }
    Ok(Observation::new(views))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn obs(values: &[f32]) -> Observation {
        Observation::new(
            values
                .iter()
                .map(|&v| View::filled(2, 2, 3, v).unwrap())
                .collect(),
        )
    }

    #[test]
    fn mse_hand_computed() {
        let a = View::new(2, 1, 1, vec![0.0, 1.0]).unwrap();
        let b = View::new(2, 1, 1, vec![0.5, 0.5]).unwrap();
        // ((0.5)^2 + (0.5)^2) / 2 = 0.25.
        assert_eq!(mse(&a, &b).unwrap(), 0.25);
        assert_eq!(mse(&a, &a).unwrap(), 0.0);
        let c = View::new(1, 2, 1, vec![0.0, 1.0]).unwrap();
        assert!(matches!(mse(&a, &c), Err(Error::ShapeMismatch { .. })));
    }

    #[test]
    fn max_over_views_hand_computed() {
        // Differences per view: 0.25, 0.5, 0.125 -> MSE 0.0625, 0.25, 0.015625.
        let a = obs(&[0.5, 0.5, 0.5]);
        let b = obs(&[0.75, 0.0, 0.625]);
        assert_eq!(max_view_mse(&a, &b).unwrap(), 0.25);
        assert!(max_view_mse(&a, &obs(&[0.5, 0.5])).is_err());
    }

    #[test]
    fn mean_of_two() {
        let m = mean_observation(&[&obs(&[0.25, 1.0]), &obs(&[0.75, 0.0])]).unwrap();
        assert_eq!(m, obs(&[0.5, 0.5]));
        assert!(mean_observation(&[]).is_err());
    }
}
