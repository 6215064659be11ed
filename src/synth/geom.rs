//! 2-D geometry for the generator: arc-length paths and polyline resampling. The primitives
//! shared with the renderer and the metrics (points, oriented boxes, clipping) live in
//! [`crate::scene::geometry`].

use std::f64::consts::PI;

pub use crate::scene::geometry::{OBox, P2, clip_polyline, dist, dot, lerp, sub};

/// Wraps an angle to `(-pi, pi]`.
pub fn wrap_angle(a: f64) -> f64 {
    let mut a = a % (2.0 * PI);
    if a > PI {
        a -= 2.0 * PI;
    } else if a <= -PI {
        a += 2.0 * PI;
    }
    a
}

/// A rigid 2-D transform `p -> R(yaw) p + t`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rigid {
    pub t: P2,
    pub yaw: f64,
}

impl Rigid {
    /// The transform that maps a frame whose origin sits at `pos` with heading `yaw` to the
    /// identity, i.e. world -> local frame of that pose.
    pub fn to_local(pos: P2, yaw: f64) -> Self {
        let (s, c) = yaw.sin_cos();
        // p_local = R(-yaw) (p - pos)
        Rigid {
            t: [-(c * pos[0] + s * pos[1]), s * pos[0] - c * pos[1]],
            yaw: -yaw,
        }
    }

    pub fn apply(&self, p: P2) -> P2 {
        let r = self.rotate(p);
        [r[0] + self.t[0], r[1] + self.t[1]]
    }

    /// The rotation alone, for vectors (velocities) rather than points.
    pub fn rotate(&self, v: P2) -> P2 {
        let (s, c) = self.yaw.sin_cos();
        [c * v[0] - s * v[1], s * v[0] + c * v[1]]
    }

    pub fn apply_all(&self, pts: &[P2]) -> Vec<P2> {
        pts.iter().map(|&p| self.apply(p)).collect()
    }
}

/// A dense polyline parameterised by arc length `s` (any origin), with a heading per vertex.
/// Queries outside the covered range extrapolate along the end headings, so agents and the ego
/// can run a little past the ends without special cases.
#[derive(Debug, Clone)]
pub struct Path {
    pts: Vec<P2>,
    s: Vec<f64>,
    heading: Vec<f64>,
}

impl Path {
    /// Builds a path through `pts` (at least 2 distinct points); `s_first` is the arc length
    /// assigned to the first point. Headings are unwrapped central differences.
    pub fn from_points(pts: Vec<P2>, s_first: f64) -> Self {
        assert!(pts.len() >= 2, "a path needs 2 points");
        let n = pts.len();
        let mut s = Vec::with_capacity(n);
        s.push(s_first);
        for i in 1..n {
            let d = dist(pts[i - 1], pts[i]);
            s.push(s[i - 1] + d.max(1e-9));
        }
        let seg_heading = |i: usize| (pts[i + 1][1] - pts[i][1]).atan2(pts[i + 1][0] - pts[i][0]);
        let mut heading = Vec::with_capacity(n);
        for i in 0..n {
            let h = if i == 0 {
                seg_heading(0)
            } else if i == n - 1 {
                seg_heading(n - 2)
            } else {
                let a = seg_heading(i - 1);
                a + wrap_angle(seg_heading(i) - a) * 0.5
            };
            heading.push(h);
        }
        for i in 1..n {
            heading[i] = heading[i - 1] + wrap_angle(heading[i] - heading[i - 1]);
        }
        Path { pts, s, heading }
    }

    /// Integrates a curvature profile `kappa(s)` from pose (`start`, `heading0`) at arc length
    /// `s_min` up to `s_max` with step `ds` (midpoint rule on the heading, exact for arcs up to
    /// the chord error). Headings are stored exactly.
    pub fn integrate(
        s_min: f64,
        s_max: f64,
        ds: f64,
        start: P2,
        heading0: f64,
        kappa: impl Fn(f64) -> f64,
    ) -> Self {
        let n = ((s_max - s_min) / ds).ceil().max(1.0) as usize;
        let step = (s_max - s_min) / n as f64;
        let mut pts = Vec::with_capacity(n + 1);
        let mut s = Vec::with_capacity(n + 1);
        let mut heading = Vec::with_capacity(n + 1);
        let (mut p, mut h) = (start, heading0);
        pts.push(p);
        s.push(s_min);
        heading.push(h);
        for i in 0..n {
            let s0 = s_min + step * i as f64;
            let k_mid = kappa(s0 + 0.5 * step);
            let h_mid = h + 0.5 * step * k_mid;
            p = [p[0] + step * h_mid.cos(), p[1] + step * h_mid.sin()];
            h += step * k_mid;
            pts.push(p);
            s.push(s0 + step);
            heading.push(h);
        }
        Path { pts, s, heading }
    }

    /// A straight path from `a` to `b`, `s = 0` at `a`.
    pub fn line(a: P2, b: P2) -> Self {
        Path::from_points(vec![a, b], 0.0)
    }

    pub fn s_max(&self) -> f64 {
        self.s[self.s.len() - 1]
    }

    pub fn points(&self) -> &[P2] {
        &self.pts
    }

    /// Index `i` with `s[i] <= s < s[i+1]`, clamped to the valid segment range.
    fn seg(&self, s: f64) -> usize {
        let n = self.s.len();
        match self.s.binary_search_by(|v| v.total_cmp(&s)) {
            Ok(i) => i.min(n - 2),
            Err(i) => i.saturating_sub(1).min(n - 2),
        }
    }

    /// Position at arc length `s` (linear interpolation, extrapolated past the ends).
    pub fn point_at(&self, s: f64) -> P2 {
        let n = self.s.len();
        if s <= self.s[0] {
            let h = self.heading[0];
            let d = s - self.s[0];
            return [self.pts[0][0] + d * h.cos(), self.pts[0][1] + d * h.sin()];
        }
        if s >= self.s[n - 1] {
            let h = self.heading[n - 1];
            let d = s - self.s[n - 1];
            return [
                self.pts[n - 1][0] + d * h.cos(),
                self.pts[n - 1][1] + d * h.sin(),
            ];
        }
        let i = self.seg(s);
        let f = (s - self.s[i]) / (self.s[i + 1] - self.s[i]);
        lerp(self.pts[i], self.pts[i + 1], f)
    }

    /// Heading (rad, unwrapped along the path) at arc length `s`.
    pub fn heading_at(&self, s: f64) -> f64 {
        let n = self.s.len();
        if s <= self.s[0] {
            return self.heading[0];
        }
        if s >= self.s[n - 1] {
            return self.heading[n - 1];
        }
        let i = self.seg(s);
        let f = (s - self.s[i]) / (self.s[i + 1] - self.s[i]);
        self.heading[i] + f * (self.heading[i + 1] - self.heading[i])
    }

    /// Signed curvature (1/m, left positive) at `s`, a central difference of the heading over
    /// +-`h` metres (smooths the vertex-to-vertex jitter of point-built paths).
    pub fn curvature_at(&self, s: f64, h: f64) -> f64 {
        (self.heading_at(s + h) - self.heading_at(s - h)) / (2.0 * h)
    }

    /// The path shifted sideways by `d` metres (left positive), same `s` origin. Exact for
    /// straight lines and arcs (offsets of arcs are arcs) as long as `|d|` is below the radius.
    pub fn offset(&self, d: f64) -> Path {
        let pts = self
            .pts
            .iter()
            .zip(&self.heading)
            .map(|(p, h)| [p[0] - d * h.sin(), p[1] + d * h.cos()])
            .collect();
        Path::from_points(pts, self.s[0])
    }

    /// Points between arc lengths `a` and `b` (both ends included, interpolated).
    pub fn slice(&self, a: f64, b: f64) -> Vec<P2> {
        let mut out = vec![self.point_at(a)];
        for (p, &s) in self.pts.iter().zip(&self.s) {
            if s > a && s < b {
                out.push(*p);
            }
        }
        out.push(self.point_at(b));
        out
    }

    /// Arc length of the path point closest to `p` (vertex-accurate; paths here are dense).
    pub fn project(&self, p: P2) -> f64 {
        let mut best = (f64::INFINITY, self.s[0]);
        for i in 0..self.pts.len() - 1 {
            let (a, b) = (self.pts[i], self.pts[i + 1]);
            let ab = sub(b, a);
            let l2 = dot(ab, ab).max(1e-12);
            let f = (dot(sub(p, a), ab) / l2).clamp(0.0, 1.0);
            let q = lerp(a, b, f);
            let d = dist(p, q);
            if d < best.0 {
                best = (d, self.s[i] + f * (self.s[i + 1] - self.s[i]));
            }
        }
        best.1
    }
}

/// Resamples an open polyline at uniform arc-length `spacing` (both end points kept; a tail
/// shorter than a quarter spacing is merged into the end point). Interior vertices are not kept,
/// which is what we want for the dense (0.25 m) curves the generator produces; a sharp corner
/// would be cut by less than `spacing / 2` (the generator's corners are filleted).
pub fn resample(pts: &[P2], spacing: f64) -> Vec<P2> {
    let mut out = Vec::new();
    if pts.is_empty() {
        return out;
    }
    out.push(pts[0]);
    let mut carry = 0.0; // distance since the last emitted point
    for w in pts.windows(2) {
        let (a, b) = (w[0], w[1]);
        let l = dist(a, b);
        if l < 1e-12 {
            continue;
        }
        let mut t = spacing - carry;
        while t < l - 1e-9 {
            out.push(lerp(a, b, t / l));
            t += spacing;
        }
        carry = l - (t - spacing);
    }
    let last = pts[pts.len() - 1];
    if dist(*out.last().unwrap(), last) > 1e-6 {
        // Merge a tiny tail into the end point rather than emit a near-duplicate.
        if out.len() >= 2 && dist(*out.last().unwrap(), last) < 0.25 * spacing {
            out.pop();
        }
        out.push(last);
    }
    out
}

/// Subdivides a closed polygon (no repeated first point): every edge is split into equal pieces
/// no longer than `spacing`, so the corners are kept exactly. The output is again without the
/// repeated first point (renderers close polygon exteriors themselves).
pub fn subdivide_closed(poly: &[P2], spacing: f64) -> Vec<P2> {
    let mut out = Vec::new();
    for i in 0..poly.len() {
        let (a, b) = (poly[i], poly[(i + 1) % poly.len()]);
        let pieces = (dist(a, b) / spacing).ceil().max(1.0) as usize;
        for k in 0..pieces {
            out.push(lerp(a, b, k as f64 / pieces as f64));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn arc_integration_closes_a_quarter_circle() {
        let r = 20.0;
        let p = Path::integrate(0.0, r * PI / 2.0, 0.25, [0.0, 0.0], 0.0, |_| 1.0 / r);
        let end = p.point_at(p.s_max());
        assert!(dist(end, [r, r]) < 1e-3, "{end:?}");
        assert!((p.heading_at(p.s_max()) - PI / 2.0).abs() < 1e-9);
        assert!((p.curvature_at(10.0, 1.0) - 1.0 / r).abs() < 1e-9);
        // Offsetting an arc to the inside shrinks its radius.
        let inner = p.offset(5.0);
        assert!(dist(inner.point_at(inner.s_max()), [r - 5.0, r]) < 1e-3);
        let c = std::f64::consts::FRAC_1_SQRT_2;
        assert!((p.project([r * c, r - r * c]) - r * PI / 4.0).abs() < 0.05);
    }

    #[test]
    fn resample_and_clip() {
        let pts = resample(&[[0.0, 0.0], [10.0, 0.0], [10.0, 3.0]], 1.0);
        assert_eq!(pts.len(), 14);
        for w in pts.windows(2) {
            assert!(dist(w[0], w[1]) <= 1.0 + 1e-9);
        }
        let runs = clip_polyline(&[[-80.0, 0.0], [0.0, 0.0], [0.0, 80.0], [10.0, 80.0]], 60.0);
        assert_eq!(runs.len(), 1);
        assert_eq!(runs[0], vec![[-60.0, 0.0], [0.0, 0.0], [0.0, 60.0]]);
        let sq = subdivide_closed(&[[0.0, 0.0], [2.5, 0.0], [2.5, 1.0], [0.0, 1.0]], 1.0);
        assert_eq!(sq.len(), 8);
        assert!(sq.contains(&[2.5, 0.0]) && sq.contains(&[0.0, 1.0]));
        let two = clip_polyline(
            &[[-10.0, 0.0], [-10.0, 70.0], [10.0, 70.0], [10.0, 0.0]],
            60.0,
        );
        assert_eq!(two.len(), 2);
    }

    #[test]
    fn box_overlap() {
        let a = OBox {
            c: [0.0, 0.0],
            yaw: 0.0,
            length: 4.0,
            width: 2.0,
        };
        let mut b = OBox {
            c: [3.9, 0.0],
            yaw: PI / 2.0,
            length: 4.0,
            width: 2.0,
        };
        assert!(!a.overlaps(&b)); // b's half width along x is 1: 3.9 - 1 > 2
        b.c = [2.9, 0.0];
        assert!(a.overlaps(&b));
        // Diagonal box whose bounding box overlaps `a` but the box itself does not.
        b.c = [3.0, 3.0];
        b.yaw = PI / 4.0;
        assert!(!a.overlaps(&b));
        b.c = [2.5, 2.5];
        assert!(a.overlaps(&b));
        let t = Rigid::to_local([5.0, 1.0], PI / 2.0);
        let q = t.apply([5.0, 3.0]);
        assert!(dist(q, [2.0, 0.0]) < 1e-12);
    }
}
