//! Plane fitting to back-projected depth points: the least-squares plane by SVD of the centred points
//! (normal = right singular vector of the smallest singular value), and two robust variants against points
//! that belong to neighbouring objects or the bin: RANSAC followed by a least-squares refit on the
//! inliers, and an iteratively trimmed refit (drop points beyond k robust standard deviations, refit).
//!
//! Units: whatever the points are in (millimetres in this crate); thresholds are in the same unit.

use nalgebra::{Matrix3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// An oriented plane: the points `p` with `normal . (p - point) = 0`; `normal` has unit length.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Plane {
    /// A point on the plane (the centroid of the fitted points).
    pub point: Vector3<f64>,
    /// Unit normal.
    pub normal: Vector3<f64>,
}

impl Plane {
    /// Signed distance of `p` from the plane, positive on the side the normal points to.
    pub fn signed_distance(&self, p: &Vector3<f64>) -> f64 {
        self.normal.dot(&(p - self.point))
    }

    /// Flips the normal, if needed, so that it points towards `viewpoint` (the camera origin for a
    /// surface seen by the camera).
    pub fn oriented_towards(mut self, viewpoint: &Vector3<f64>) -> Plane {
        if self.signed_distance(viewpoint) < 0.0 {
            self.normal = -self.normal;
        }
        self
    }

    /// Where the ray `origin + s * direction` (s > 0) meets the plane; `None` when the ray is (nearly)
    /// parallel to the plane (|cos| of the angle between ray and normal below `min_cos`) or the
    /// intersection is behind the origin.
    pub fn intersect_ray(
        &self,
        origin: &Vector3<f64>,
        direction: &Vector3<f64>,
        min_cos: f64,
    ) -> Option<Vector3<f64>> {
        let along = self.normal.dot(direction);
        if along.abs() < min_cos * direction.norm() {
            return None;
        }
        let s = self.normal.dot(&(self.point - origin)) / along;
        (s > 0.0).then(|| origin + direction * s)
    }
}

/// Why no plane could be fitted.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FitFailure {
    /// Fewer than three points, or fewer than the caller's minimum.
    TooFewPoints,
    /// The points lie on a line (or a point): the spread across the principal direction is below
    /// `min_spread_ratio` of the spread along it, so the plane's orientation is undetermined.
    Degenerate,
    /// A point is not finite.
    NonFinite,
    /// The robust fit kept fewer inliers than required.
    TooFewInliers,
}

/// A least-squares plane with its quality.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PlaneFit {
    /// The plane (unoriented: the normal's sign is the SVD's; orient it with [`Plane::oriented_towards`]).
    pub plane: Plane,
    /// Singular values of the centred `[points, 3]` matrix, descending.
    pub singular_values: [f64; 3],
    /// Root mean square point-to-plane distance of the fitted points.
    pub rms: f64,
    /// Number of points the plane was fitted to.
    pub points: usize,
}

/// Least-squares plane through `points` (at least 3) by SVD of the centred points.
///
/// The right singular vectors of the centred `[n, 3]` matrix M are those of the 3x3 scatter matrix
/// MᵀM (its singular values are the squares of M's), so the SVD is taken of the scatter, accumulated in
/// f64; the normal is the singular vector of the smallest singular value. `min_spread_ratio` rejects
/// (nearly) collinear points: the second singular value must be at least that fraction of the first.
pub fn fit_plane_svd(
    points: &[Vector3<f64>],
    min_spread_ratio: f64,
) -> Result<PlaneFit, FitFailure> {
    if points.len() < 3 {
        return Err(FitFailure::TooFewPoints);
    }
    if points
        .iter()
        .any(|p| !(p.x.is_finite() && p.y.is_finite() && p.z.is_finite()))
    {
        return Err(FitFailure::NonFinite);
    }
    let centroid = points.iter().sum::<Vector3<f64>>() / points.len() as f64;
    let scatter = points.iter().fold(Matrix3::zeros(), |sum, p| {
        let d = p - centroid;
        sum + d * d.transpose()
    });
    let svd = scatter.svd(false, true);
    let v_t = svd
        .v_t
        .expect("SVD was asked for the right singular vectors");
    let sigma = svd.singular_values.map(|s| s.max(0.0).sqrt());
    let spread = [sigma[0], sigma[1], sigma[2]];
    if spread[0] <= 0.0 || spread[1] < min_spread_ratio * spread[0] {
        return Err(FitFailure::Degenerate);
    }
    let normal = v_t.row(2).transpose().normalize();
    let rms = spread[2] / (points.len() as f64).sqrt();
    Ok(PlaneFit {
        plane: Plane {
            point: centroid,
            normal,
        },
        singular_values: spread,
        rms,
        points: points.len(),
    })
}

/// How to protect the fit against points that are not on the target surface.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "method")]
pub enum RobustFit {
    /// Plain least squares over all points.
    None,
    /// RANSAC: `iterations` planes through 3 random points, the one with most points within
    /// `inlier_threshold` wins, then least squares on its inliers, repeated once with the refit
    /// plane's inliers. Deterministic: the random generator is ChaCha8 seeded with `seed`.
    Ransac {
        /// Number of 3-point hypotheses.
        iterations: usize,
        /// Inlier distance from the plane, same unit as the points (mm here).
        inlier_threshold: f64,
        /// Seed of the hypothesis sampler.
        seed: u64,
    },
    /// Least squares, then `iterations` times: keep the points within
    /// max(`k_sigma` * 1.4826 * median |residual|, `min_threshold`) and refit.
    Trimmed {
        /// Number of trim-and-refit rounds.
        iterations: usize,
        /// Width of the kept band in robust standard deviations.
        k_sigma: f64,
        /// Smallest kept band, same unit as the points (so exact data are not over-trimmed).
        min_threshold: f64,
    },
}

/// A robust plane fit and which points it kept.
#[derive(Clone, Debug, PartialEq)]
pub struct RobustPlaneFit {
    /// The final least-squares fit over the inliers.
    pub fit: PlaneFit,
    /// `inliers[i]`: whether point i was kept.
    pub inliers: Vec<bool>,
}

impl RobustPlaneFit {
    /// Number of inliers.
    pub fn inlier_count(&self) -> usize {
        self.inliers.iter().filter(|&&kept| kept).count()
    }
}

/// Fits a plane to `points` with the chosen robust method; fails with [`FitFailure::TooFewInliers`] when
/// fewer than `min_inliers` points are kept. Points are seen from the origin (the camera): RANSAC skips
/// hypotheses whose normal makes |cos| below `min_view_cos` with the line of sight to their first point
/// (planes seen edge-on, which across a depth step can collect points of both sides; 0 disables).
pub fn fit_plane_robust(
    points: &[Vector3<f64>],
    method: &RobustFit,
    min_spread_ratio: f64,
    min_inliers: usize,
    min_view_cos: f64,
) -> Result<RobustPlaneFit, FitFailure> {
    let min_inliers = min_inliers.max(3);
    if points.len() < min_inliers {
        return Err(FitFailure::TooFewPoints);
    }
    let result = match *method {
        RobustFit::None => RobustPlaneFit {
            fit: fit_plane_svd(points, min_spread_ratio)?,
            inliers: vec![true; points.len()],
        },
        RobustFit::Ransac {
            iterations,
            inlier_threshold,
            seed,
        } => ransac(
            points,
            iterations,
            inlier_threshold,
            seed,
            (min_spread_ratio, min_view_cos),
            min_inliers,
        )?,
        RobustFit::Trimmed {
            iterations,
            k_sigma,
            min_threshold,
        } => trimmed(
            points,
            iterations,
            k_sigma,
            min_threshold,
            min_spread_ratio,
            min_inliers,
        )?,
    };
    if result.inlier_count() < min_inliers {
        return Err(FitFailure::TooFewInliers);
    }
    Ok(result)
}

fn ransac(
    points: &[Vector3<f64>],
    iterations: usize,
    threshold: f64,
    seed: u64,
    (min_spread_ratio, min_view_cos): (f64, f64),
    min_inliers: usize,
) -> Result<RobustPlaneFit, FitFailure> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let count_within = |plane: &Plane| {
        points
            .iter()
            .filter(|p| plane.signed_distance(p).abs() <= threshold)
            .count()
    };
    let mut best: Option<(usize, Plane)> = None;
    for _ in 0..iterations {
        let a = rng.random_range(0..points.len());
        let b = rng.random_range(0..points.len());
        let c = rng.random_range(0..points.len());
        let normal = (points[b] - points[a]).cross(&(points[c] - points[a]));
        let length = normal.norm();
        let sight = points[a].norm();
        if length <= 1e-12 || normal.dot(&points[a]).abs() < min_view_cos * length * sight {
            continue;
        }
        let plane = Plane {
            point: points[a],
            normal: normal / length,
        };
        let count = count_within(&plane);
        if best.is_none_or(|(best_count, _)| count > best_count) {
            best = Some((count, plane));
        }
    }
    // Without a usable hypothesis (all triples collinear) the least-squares fit decides degeneracy.
    let mut plane = match best {
        Some((_, plane)) => plane,
        None => fit_plane_svd(points, min_spread_ratio)?.plane,
    };
    let mut result = None;
    // Two refits: the hypothesis's inliers, then the refit plane's.
    for _ in 0..2 {
        let inliers: Vec<bool> = points
            .iter()
            .map(|p| plane.signed_distance(p).abs() <= threshold)
            .collect();
        let kept: Vec<Vector3<f64>> = select(points, &inliers);
        if kept.len() < min_inliers {
            return Err(FitFailure::TooFewInliers);
        }
        let fit = fit_plane_svd(&kept, min_spread_ratio).map_err(|failure| match failure {
            FitFailure::TooFewPoints => FitFailure::TooFewInliers,
            other => other,
        })?;
        plane = fit.plane;
        result = Some(RobustPlaneFit { fit, inliers });
    }
    Ok(result.expect("the refit loop runs at least once"))
}

fn trimmed(
    points: &[Vector3<f64>],
    iterations: usize,
    k_sigma: f64,
    min_threshold: f64,
    min_spread_ratio: f64,
    min_inliers: usize,
) -> Result<RobustPlaneFit, FitFailure> {
    let mut inliers = vec![true; points.len()];
    let mut fit = fit_plane_svd(points, min_spread_ratio)?;
    for _ in 0..iterations {
        let mut residuals: Vec<f64> = points
            .iter()
            .map(|p| fit.plane.signed_distance(p).abs())
            .collect();
        let threshold = (k_sigma * 1.4826 * median(&mut residuals)).max(min_threshold);
        let next: Vec<bool> = points
            .iter()
            .map(|p| fit.plane.signed_distance(p).abs() <= threshold)
            .collect();
        if next == inliers {
            break;
        }
        inliers = next;
        if inliers.iter().filter(|&&kept| kept).count() < min_inliers {
            return Err(FitFailure::TooFewInliers);
        }
        fit = fit_plane_svd(&select(points, &inliers), min_spread_ratio).map_err(|failure| {
            match failure {
                FitFailure::TooFewPoints => FitFailure::TooFewInliers,
                other => other,
            }
        })?;
    }
    Ok(RobustPlaneFit { fit, inliers })
}

fn select(points: &[Vector3<f64>], keep: &[bool]) -> Vec<Vector3<f64>> {
    points
        .iter()
        .zip(keep)
        .filter(|&(_, &kept)| kept)
        .map(|(p, _)| *p)
        .collect()
}

/// Median of `values` (reorders them); 0 for an empty slice.
pub(crate) fn median(values: &mut [f64]) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    let middle = values.len() / 2;
    let (_, value, _) = values.select_nth_unstable_by(middle, f64::total_cmp);
    *value
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Points on the plane through `origin` with unit `normal`, on a grid of `side` x `side` spanning
    /// `extent` (same unit), each shifted along the normal by a deterministic pseudo-noise of amplitude
    /// `noise`.
    fn plane_points(
        origin: Vector3<f64>,
        normal: Vector3<f64>,
        side: usize,
        extent: f64,
        noise: f64,
    ) -> Vec<Vector3<f64>> {
        let helper = if normal.x.abs() < 0.9 {
            Vector3::x()
        } else {
            Vector3::y()
        };
        let e1 = normal.cross(&helper).normalize();
        let e2 = normal.cross(&e1);
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut points = Vec::new();
        for i in 0..side {
            for j in 0..side {
                let a = (i as f64 / (side - 1) as f64 - 0.5) * extent;
                let b = (j as f64 / (side - 1) as f64 - 0.5) * extent;
                let offset = noise * (rng.random::<f64>() * 2.0 - 1.0);
                points.push(origin + e1 * a + e2 * b + normal * offset);
            }
        }
        points
    }

    fn angle_deg(a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
        a.normalize()
            .dot(&b.normalize())
            .clamp(-1.0, 1.0)
            .acos()
            .to_degrees()
    }

    #[test]
    fn svd_recovers_a_known_normal_within_half_a_degree() {
        let normal = Vector3::new(0.3, -0.5, -0.8).normalize();
        let origin = Vector3::new(40.0, -25.0, 850.0);
        // 1 mm of uniform noise over a 30 mm patch, like a depth sensor at under a metre.
        let points = plane_points(origin, normal, 15, 30.0, 1.0);
        let fit = fit_plane_svd(&points, 0.05).expect("a plane");
        let oriented = fit.plane.oriented_towards(&Vector3::zeros());
        assert!(
            angle_deg(&oriented.normal, &normal) < 0.5,
            "{:?}",
            oriented.normal
        );
        assert!(oriented.signed_distance(&Vector3::zeros()) > 0.0);
        assert!(
            fit.rms > 0.3 && fit.rms < 0.7,
            "rms {} for uniform noise of +-1",
            fit.rms
        );
        assert!((oriented.signed_distance(&origin)).abs() < 0.2);
    }

    #[test]
    fn exact_points_fit_exactly() {
        let normal = Vector3::new(0.0, 0.0, -1.0);
        let points = plane_points(Vector3::new(0.0, 0.0, 500.0), normal, 5, 10.0, 0.0);
        let fit = fit_plane_svd(&points, 0.05).expect("a plane");
        assert!(fit.rms < 1e-9);
        assert!(fit.plane.normal.z.abs() > 1.0 - 1e-12);
        assert_eq!(fit.points, 25);
    }

    #[test]
    fn collinear_and_coincident_points_are_degenerate() {
        let line: Vec<Vector3<f64>> = (0..20)
            .map(|i| Vector3::new(f64::from(i), 2.0 * f64::from(i), 500.0 + 0.5 * f64::from(i)))
            .collect();
        assert_eq!(fit_plane_svd(&line, 0.05), Err(FitFailure::Degenerate));
        let same = vec![Vector3::new(1.0, 2.0, 3.0); 10];
        assert_eq!(fit_plane_svd(&same, 0.05), Err(FitFailure::Degenerate));
        assert_eq!(
            fit_plane_svd(&line[..2], 0.05),
            Err(FitFailure::TooFewPoints)
        );
        let ransac = RobustFit::Ransac {
            iterations: 50,
            inlier_threshold: 2.0,
            seed: 1,
        };
        assert_eq!(
            fit_plane_robust(&line, &ransac, 0.05, 10, 0.0).map(|_| ()),
            Err(FitFailure::Degenerate)
        );
        let mut bad = line.clone();
        bad[3].x = f64::NAN;
        assert_eq!(fit_plane_svd(&bad, 0.05), Err(FitFailure::NonFinite));
    }

    /// A quarter of the points lie on another surface (a neighbour 40 mm closer, tilted): plain least
    /// squares is pulled off, RANSAC recovers the true normal and rejects every intruder.
    #[test]
    fn ransac_rejects_a_neighbouring_surface() {
        let normal = Vector3::new(0.1, 0.2, -1.0).normalize();
        let mut points = plane_points(Vector3::new(0.0, 0.0, 800.0), normal, 14, 30.0, 0.5);
        let other_normal = Vector3::new(0.7, 0.0, -0.7).normalize();
        let intruders = plane_points(Vector3::new(5.0, 5.0, 760.0), other_normal, 8, 12.0, 0.5);
        let n_true = points.len();
        points.extend(intruders);
        let plain = fit_plane_svd(&points, 0.05).expect("a plane");
        assert!(
            angle_deg(
                &plain.plane.oriented_towards(&Vector3::zeros()).normal,
                &normal
            ) > 5.0
        );
        let method = RobustFit::Ransac {
            iterations: 100,
            inlier_threshold: 2.0,
            seed: 3,
        };
        let robust = fit_plane_robust(&points, &method, 0.05, 20, 0.0).expect("a robust plane");
        let oriented = robust.fit.plane.oriented_towards(&Vector3::zeros());
        assert!(
            angle_deg(&oriented.normal, &normal) < 0.5,
            "{:?}",
            oriented.normal
        );
        assert!(robust.inliers[..n_true].iter().filter(|&&k| k).count() > n_true * 9 / 10);
        assert!(
            robust.inliers[n_true..].iter().all(|&k| !k),
            "kept an intruder"
        );
    }

    /// One point in ten is a spike 15-40 mm off the surface (depth noise at an edge): the trimmed refit
    /// drops them all; from a start this close, the trimming converges. (A quarter of points on a
    /// second surface pulls the first least-squares fit too far for trimming: that is RANSAC's case.)
    #[test]
    fn trimmed_refit_drops_spikes() {
        let normal = Vector3::new(-0.2, 0.1, -1.0).normalize();
        let mut points = plane_points(Vector3::new(10.0, 0.0, 700.0), normal, 14, 30.0, 0.5);
        let mut spikes = Vec::new();
        for (index, point) in points.iter_mut().enumerate() {
            if index % 10 == 3 {
                *point -= normal * (15.0 + (index % 7) as f64 * 4.0);
                spikes.push(index);
            }
        }
        let plain = fit_plane_svd(&points, 0.05).expect("a plane");
        let method = RobustFit::Trimmed {
            iterations: 10,
            k_sigma: 2.5,
            min_threshold: 1.0,
        };
        let robust = fit_plane_robust(&points, &method, 0.05, 20, 0.0).expect("a robust plane");
        let oriented = robust.fit.plane.oriented_towards(&Vector3::zeros());
        assert!(
            angle_deg(&oriented.normal, &normal) < 0.5,
            "{:?}",
            oriented.normal
        );
        assert!(robust.fit.rms < 0.5 * plain.rms);
        assert!(spikes.iter().all(|&index| !robust.inliers[index]));
        assert!(robust.inlier_count() > points.len() - spikes.len() - 10);
    }

    #[test]
    fn ransac_is_deterministic_and_counts_inliers() {
        let normal = Vector3::new(0.0, 0.3, -1.0).normalize();
        let points = plane_points(Vector3::new(0.0, 0.0, 600.0), normal, 10, 20.0, 0.3);
        let method = RobustFit::Ransac {
            iterations: 30,
            inlier_threshold: 1.0,
            seed: 11,
        };
        let a = fit_plane_robust(&points, &method, 0.05, 10, 0.0).expect("a plane");
        let b = fit_plane_robust(&points, &method, 0.05, 10, 0.0).expect("a plane");
        assert_eq!(a, b);
        assert_eq!(a.inlier_count(), 100);
        assert_eq!(
            fit_plane_robust(&points, &method, 0.05, 101, 0.0).map(|_| ()),
            Err(FitFailure::TooFewPoints)
        );
    }

    #[test]
    fn ray_intersection_and_orientation() {
        let plane = Plane {
            point: Vector3::new(0.0, 0.0, 1000.0),
            normal: Vector3::new(0.0, 0.0, 1.0),
        }
        .oriented_towards(&Vector3::zeros());
        assert_eq!(plane.normal, Vector3::new(0.0, 0.0, -1.0));
        let hit = plane
            .intersect_ray(&Vector3::zeros(), &Vector3::new(0.5, -0.25, 1.0), 1e-3)
            .expect("ray meets the plane");
        assert!((hit - Vector3::new(500.0, -250.0, 1000.0)).norm() < 1e-9);
        assert!(
            plane
                .intersect_ray(&Vector3::zeros(), &Vector3::new(1.0, 0.0, 0.0), 1e-3)
                .is_none()
        );
        assert!(
            plane
                .intersect_ray(&Vector3::zeros(), &Vector3::new(0.0, 0.0, -1.0), 1e-3)
                .is_none()
        );
    }

    #[test]
    fn median_of_odd_and_even_counts() {
        assert_eq!(median(&mut [3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&mut [4.0, 1.0, 3.0, 2.0]), 3.0);
        assert_eq!(median(&mut []), 0.0);
    }
}
