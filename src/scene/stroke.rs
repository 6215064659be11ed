//! Anti-aliased polyline strokes (round caps, round joins) into an opaque RGBA image: the map
//! lines of the BEV-HD map.
//!
//! A pixel's coverage is `clamp(w / 2 + 0.5 - d, 0, 1)`, with `d` the distance from the pixel's
//! centre to the polyline: the area of the pixel a straight edge covers, exact for axis-aligned
//! edges and within a few percent at any slope. The polyline is one shape: each pixel keeps
//! the largest coverage over the segments and is blended once, so joins are not painted twice.
//! Each segment visits, row by row, only the pixels its capsule can reach.
//!
//! Why not a general rasteriser (tiny-skia, which still fills the crossings and the ego box):
//! building each stroke's outline and rasterising it 4 x 4 supersampled took about 90 us per
//! 20-point polyline, most of a request's render time (issue 16's request path); the distance
//! form is a few hundred pixel visits per segment. Deterministic: the same input gives the
//! same bytes on every machine (plain `f64` arithmetic, no parallelism).

/// Reused buffers of [`stroke`] (one per image being drawn).
#[derive(Default)]
pub struct Scratch {
    /// Coverage (0-255) over the polyline's bounding box, row-major.
    cov: Vec<u8>,
    /// Per bounding-box row, the columns visited: `[lo, hi)` (`lo >= hi` when none).
    span: Vec<(usize, usize)>,
}

/// Rows of an opaque RGBA image `width x height` (alpha is left as it is): `rgba` holds rows
/// `row0 .. row0 + rgba.len() / (4 width)`, the whole image or a band of it. A stroke drawn
/// band by band gives the same bytes as drawn on the whole image (each pixel's coverage
/// depends only on its own position), so bands can be drawn in parallel.
pub struct Surface<'a> {
    pub rgba: &'a mut [u8],
    pub width: usize,
    pub height: usize,
    pub row0: usize,
}

impl<'a> Surface<'a> {
    /// The whole image.
    pub fn whole(rgba: &'a mut [u8], width: usize, height: usize) -> Self {
        Surface {
            rgba,
            width,
            height,
            row0: 0,
        }
    }
}

/// Strokes the polyline `pts` (pixel coordinates, `x` right, `y` down, pixel `(u, v)` covering
/// `[u, u + 1) x [v, v + 1)`) `width` pixels wide in the opaque `color`. A polyline with no
/// length (one point, or one point repeated) draws nothing, as a zero-length path does; so
/// does one with a non-finite coordinate (callers split polylines there).
pub fn stroke(
    img: &mut Surface<'_>,
    pts: &[[f64; 2]],
    width: f64,
    color: [u8; 3],
    s: &mut Scratch,
) {
    let rows = img.rgba.len() / (img.width * 4).max(1);
    assert!(img.rgba.len() == img.width * rows * 4 && img.row0 + rows <= img.height);
    let Some(&first) = pts.first() else { return };
    if pts.iter().all(|p| *p == first)
        || pts.iter().flatten().any(|c| !c.is_finite())
        || !(width > 0.0 && width.is_finite())
    {
        return;
    }
    // Pixels whose centre is within `reach` of the polyline get some coverage.
    let reach = width / 2.0 + 0.5;
    let (mut lo, mut hi) = (first, first);
    for p in pts {
        for k in 0..2 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    // Pixel indices whose centres (i + 0.5) lie within [lo - reach, hi + reach], in the image.
    let first_px = |c: f64| (c - reach - 0.5).ceil().max(0.0);
    let last_px = |c: f64, n: usize| (c + reach - 0.5).floor().min(n as f64 - 1.0);
    let (u0, u1) = (first_px(lo[0]), last_px(hi[0], img.width));
    // Rows outside the band are left to the other bands.
    let v0 = first_px(lo[1]).max(img.row0 as f64);
    let v1 = last_px(hi[1], img.height).min((img.row0 + rows) as f64 - 1.0);
    if u0 > u1 || v0 > v1 {
        return; // off the image
    }
    let (u0, v0) = (u0 as usize, v0 as usize);
    let (bw, bh) = (u1 as usize - u0 + 1, v1 as usize - v0 + 1);
    s.cov.clear();
    s.cov.resize(bw * bh, 0);
    s.span.clear();
    s.span.resize(bh, (usize::MAX, 0));

    for seg in pts.windows(2) {
        let (a, b) = (seg[0], seg[1]);
        let d = [b[0] - a[0], b[1] - a[1]];
        let len2 = d[0] * d[0] + d[1] * d[1];
        let inv_len2 = if len2 > 0.0 { 1.0 / len2 } else { 0.0 };
        let (sx0, sx1) = (a[0].min(b[0]) - reach, a[0].max(b[0]) + reach);
        let rv0 = first_px(a[1].min(b[1])).max(v0 as f64);
        let rv1 = last_px(a[1].max(b[1]), img.height).min(v1);
        if rv0 > rv1 {
            continue;
        }
        // Half the width, along a row, of the band of points within `reach` of the segment's
        // line (none for a horizontal segment: then every row in reach spans the segment).
        let band = if d[1].abs() > 1e-9 {
            reach * len2.sqrt() / d[1].abs()
        } else {
            f64::INFINITY
        };
        for v in rv0 as usize..=rv1 as usize {
            let yc = v as f64 + 0.5;
            // The capsule's pixels on this row lie in the band, within the segment's x-extent
            // widened by `reach`.
            let (mut xl, mut xr) = (sx0, sx1);
            if band.is_finite() {
                let xc = a[0] + d[0] * (yc - a[1]) / d[1];
                (xl, xr) = (xl.max(xc - band), xr.min(xc + band));
            }
            let ru0 = (xl - 0.5).ceil().max(u0 as f64);
            let ru1 = (xr - 0.5).floor().min(u1);
            if ru0 > ru1 {
                continue;
            }
            let (ru0, ru1) = (ru0 as usize, ru1 as usize);
            let row = (v - v0) * bw;
            let span = &mut s.span[v - v0];
            *span = (span.0.min(ru0), span.1.max(ru1 + 1));
            let cells = &mut s.cov[row + ru0 - u0..=row + ru1 - u0];
            let cap = Capsule {
                a,
                d,
                inv_len2,
                reach,
            };
            capsule_row(cells, ru0, cap, yc - a[1]);
        }
    }

    for (i, &(lo, hi)) in s.span.iter().enumerate() {
        if lo >= hi {
            continue;
        }
        let v = v0 + i;
        let cov = &s.cov[i * bw + lo - u0..i * bw + hi - u0];
        let r = v - img.row0;
        let px = &mut img.rgba[(r * img.width + lo) * 4..(r * img.width + hi) * 4];
        for (p, &a) in px.chunks_exact_mut(4).zip(cov) {
            if a == 0 {
                continue;
            }
            let (a, na) = (a as u32, 255 - a as u32);
            for k in 0..3 {
                p[k] = ((color[k] as u32 * a + p[k] as u32 * na + 127) / 255) as u8;
            }
        }
    }
}

/// A segment from `a` along `d` (`inv_len2 = 1 / |d|^2`, 0 for a point) widened by `reach`.
#[derive(Clone, Copy)]
struct Capsule {
    a: [f64; 2],
    d: [f64; 2],
    inv_len2: f64,
    reach: f64,
}

/// Coverage of the pixels `u0 ..` of one row (`cells`, kept as the maximum) by the capsule
/// `c` (`py`: the row centre's offset from `c.a`). Branch-free, so the compiler vectorizes
/// it: `clamp(reach - dist, 0, 1)` is the rim's coverage, 1 inside and 0 outside, the same
/// bytes as testing inside / outside first.
fn capsule_row(cells: &mut [u8], u0: usize, c: Capsule, py: f64) {
    #[inline(always)]
    fn body(cells: &mut [u8], u0: usize, c: Capsule, py: f64) {
        let Capsule {
            a,
            d,
            inv_len2,
            reach,
        } = c;
        for (i, cell) in cells.iter_mut().enumerate() {
            let px = (u0 + i) as f64 + 0.5 - a[0];
            let t = ((px * d[0] + py * d[1]) * inv_len2).clamp(0.0, 1.0);
            let (ex, ey) = (px - t * d[0], py - t * d[1]);
            let e = (ex * ex + ey * ey).sqrt();
            let q = ((reach - e).clamp(0.0, 1.0) * 255.0 + 0.5) as u8;
            *cell = (*cell).max(q);
        }
    }
    crate::kernels::multiversion!(body(cells: &mut [u8], u0: usize, c: Capsule, py: f64) -> ())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn canvas(w: usize, h: usize) -> Vec<u8> {
        [0u8, 0, 0, 255].repeat(w * h)
    }

    fn draw(
        px: &mut [u8],
        w: usize,
        h: usize,
        pts: &[[f64; 2]],
        width: f64,
        c: [u8; 3],
        s: &mut Scratch,
    ) {
        stroke(&mut Surface::whole(px, w, h), pts, width, c, s);
    }

    fn red(img: &[u8], w: usize, u: usize, v: usize) -> u8 {
        img[(v * w + u) * 4]
    }

    #[test]
    fn a_horizontal_line_covers_its_rows_by_area() {
        let (w, h) = (20, 10);
        let mut px = canvas(w, h);
        let mut s = Scratch::default();
        // 2 px wide, centred on y = 5: rows 4 and 5 fully covered, nothing else.
        draw(
            &mut px,
            w,
            h,
            &[[3.0, 5.0], [15.0, 5.0]],
            2.0,
            [255, 255, 255],
            &mut s,
        );
        for v in 0..h {
            let want = if v == 4 || v == 5 { 255 } else { 0 };
            assert_eq!(red(&px, w, 9, v), want, "row {v}");
        }
        // Ink across the line = its width (to the rounding of one coverage byte per pixel).
        let ink: u32 = (0..h).map(|v| red(&px, w, 9, v) as u32).sum();
        assert_eq!(ink, 2 * 255);
        // A 1 px line between two rows (y = 5.0): half of each.
        let mut px = canvas(w, h);
        draw(
            &mut px,
            w,
            h,
            &[[3.0, 5.0], [15.0, 5.0]],
            1.0,
            [255, 255, 255],
            &mut s,
        );
        assert_eq!((red(&px, w, 9, 4), red(&px, w, 9, 5)), (128, 128));
        // Alpha is left alone.
        assert!(px.chunks_exact(4).all(|p| p[3] == 255));
    }

    #[test]
    fn joins_are_blended_once_and_caps_are_round() {
        let (w, h) = (40, 40);
        let mut s = Scratch::default();
        let color = [200, 100, 50];
        let one = |pts: &[[f64; 2]], s: &mut Scratch| {
            let mut px = canvas(w, h);
            draw(&mut px, w, h, pts, 3.0, color, s);
            px
        };
        // A straight line split into many collinear segments = the same line in one segment.
        let split: Vec<[f64; 2]> = (0..=10).map(|i| [5.0 + 2.5 * i as f64, 20.3]).collect();
        assert_eq!(
            one(&split, &mut s),
            one(&[[5.0, 20.3], [30.0, 20.3]], &mut s)
        );
        // At the outer corner of an L both segments reach the pixel (21, 4) equally (its centre
        // is 1.41 px from the join): blended once, it is what either segment alone gives it.
        let l = one(&[[5.5, 5.5], [20.5, 5.5], [20.5, 30.5]], &mut s);
        let first_leg = one(&[[5.5, 5.5], [20.5, 5.5]], &mut s);
        assert!(red(&l, w, 21, 4) > 0 && red(&l, w, 21, 4) < 200);
        assert_eq!(red(&l, w, 21, 4), red(&first_leg, w, 21, 4));
        // Round caps: beyond the end point along the line, covered up to the radius only.
        let cap = one(&[[10.5, 10.5], [20.5, 10.5]], &mut s);
        assert_eq!(red(&cap, w, 21, 10), 200); // 1 px past the end, inside the 1.5 px radius
        assert_eq!(red(&cap, w, 23, 10), 0); // 2.5 px past the end
        // The corner is rounded: 1 px off the axis, full over the end, partial 1 px past it.
        assert_eq!(red(&cap, w, 20, 11), 200);
        assert!(red(&cap, w, 21, 11) > 0 && red(&cap, w, 21, 11) < 150);
    }

    #[test]
    fn degenerate_and_off_image_polylines_draw_nothing() {
        let (w, h) = (16, 16);
        let mut s = Scratch::default();
        for pts in [
            vec![[5.0, 5.0]],
            vec![[5.0, 5.0], [5.0, 5.0]],
            vec![[-50.0, -50.0], [-40.0, -30.0]],
            vec![[f64::NAN, 1.0], [3.0, 4.0]],
            vec![],
        ] {
            let mut px = canvas(w, h);
            draw(&mut px, w, h, &pts, 2.0, [255, 255, 255], &mut s);
            assert_eq!(px, canvas(w, h), "{pts:?}");
        }
    }

    #[test]
    fn diagonal_lines_carry_their_width_in_ink() {
        // Coverage along a cross-section of a 45-degree line sums to its width (the area rule),
        // to within 5 %.
        let (w, h) = (64, 64);
        let mut px = canvas(w, h);
        let mut s = Scratch::default();
        draw(
            &mut px,
            w,
            h,
            &[[4.0, 4.0], [60.0, 60.0]],
            2.0,
            [255, 255, 255],
            &mut s,
        );
        // Ink per image row = width / cos(45 deg) = 2 * sqrt(2) pixels.
        let ink: f64 = (0..w).map(|u| red(&px, w, u, 32) as f64 / 255.0).sum();
        let want = 2.0 * 2f64.sqrt();
        assert!((ink - want).abs() < 0.05 * want, "ink {ink} vs {want}");
    }

    #[test]
    fn bands_give_the_bytes_of_the_whole_image() {
        // Random polylines drawn in turn on the whole image and on bands of 7 rows (as the
        // renderer draws them in parallel): the same bytes, overlaps and band edges included.
        let (w, h) = (50, 45);
        let mut rng = crate::rng::SplitMix64::new(7);
        let lines: Vec<(Vec<[f64; 2]>, f64, [u8; 3])> = (0..12)
            .map(|i| {
                let pts = (0..2 + i % 5)
                    .map(|_| [rng.next_f64() * 70.0 - 10.0, rng.next_f64() * 65.0 - 10.0])
                    .collect();
                let c = [(40 * i) as u8, 255 - (20 * i) as u8, 90];
                (pts, 0.5 + rng.next_f64() * 6.0, c)
            })
            .collect();
        let mut s = Scratch::default();
        let mut whole = canvas(w, h);
        for (pts, width, c) in &lines {
            draw(&mut whole, w, h, pts, *width, *c, &mut s);
        }
        let mut banded = canvas(w, h);
        for (b, rgba) in banded.chunks_mut(w * 4 * 7).enumerate() {
            let mut img = Surface {
                rgba,
                width: w,
                height: h,
                row0: 7 * b,
            };
            for (pts, width, c) in &lines {
                stroke(&mut img, pts, *width, *c, &mut s);
            }
        }
        assert!(whole != canvas(w, h));
        assert_eq!(whole, banded);
    }
}
