//! The narrow phase's pair queries: GJK/EPA between two shapes, and the analytic closest points of
//! segments (capsules, spheres) against each other and against boxes.

use super::*;

/// The closest points of `a` and `b` by GJK (EPA when the cores overlap), within `margin`.
pub(super) fn gjk_hit(
    a: &Shape,
    b: &Shape,
    margin: f64,
    simplex: &mut VoronoiSimplex,
    epa: &mut EPA,
) -> Option<Hit> {
    let (g1, g2) = (a.core.support(), b.core.support());
    let pos12 = a.world.inv_mul(&b.world);
    let dir = pos12.translation.try_normalize().unwrap_or(PVec::X);
    simplex.reset(CsoPoint::from_shapes(&pos12, g1, g2, dir));
    let rr = a.radius + b.radius;
    let (p1, p2, n1) = match gjk::closest_points(&pos12, g1, g2, margin + rr, true, simplex) {
        GJKResult::ClosestPoints(p1, p2, n1) => (p1, p2, n1),
        GJKResult::Intersection => epa.closest_points(&pos12, g1, g2, simplex)?,
        GJKResult::NoIntersection(_) | GJKResult::Proximity(_) => return None,
    };
    let core_dist = (p2 - p1).dot(n1);
    let n = from_pvec(a.world.rotation * n1);
    let q1 = from_pvec(a.world.transform_point(p1));
    let q2 = from_pvec(a.world.transform_point(p2));
    let dist = core_dist - rr;
    if !(dist.is_finite() && n.iter().all(|x| x.is_finite())) || dist > margin {
        return None;
    }
    Some(Hit {
        p1: q1 + n * a.radius,
        p2: q2 - n * b.radius,
        n,
        dist,
    })
}

/// The closest points of `a` and `b` without GJK when their cores are segments (capsules,
/// spheres) or a segment and a box, at any distance (the caller applies the margin). `None` when
/// GJK must decide: other cores, or cores that touch (no direction between them; EPA gives the
/// penetration).
pub(super) fn analytic_closest(a: &Shape, b: &Shape) -> Option<Hit> {
    // (closest point of a's core, of b's core), world.
    let (c1, c2) = match (a.world_segment(), b.world_segment()) {
        (Some((p1, q1)), Some((p2, q2))) => segment_closest_points(&p1, &q1, &p2, &q2),
        (Some((p, q)), None) => segment_box_world(&p, &q, b)?,
        (None, Some((p, q))) => {
            let (on_seg, on_box) = segment_box_world(&p, &q, a)?;
            (on_box, on_seg)
        }
        (None, None) => return None,
    };
    let d = c2 - c1;
    let core_dist = d.norm();
    if core_dist <= 1e-9 || !core_dist.is_finite() {
        return None;
    }
    let n = d / core_dist;
    Some(Hit {
        p1: c1 + n * a.radius,
        p2: c2 - n * b.radius,
        n,
        dist: core_dist - (a.radius + b.radius),
    })
}

/// The closest points (on the segment, on the box) of the world segment `p q` and box shape `b`,
/// world; `None` if `b` is not a box.
pub(super) fn segment_box_world(
    p: &Vector3<f64>,
    q: &Vector3<f64>,
    b: &Shape,
) -> Option<(Vector3<f64>, Vector3<f64>)> {
    let Core::Cuboid(c) = &b.core else {
        return None;
    };
    let local = |x: &Vector3<f64>| from_pvec(b.world.inverse_transform_point(to_pvec(x)));
    let world = |x: &Vector3<f64>| from_pvec(b.world.transform_point(to_pvec(x)));
    let (s, k) = segment_box_closest_points(&local(p), &local(q), &from_pvec(c.half_extents));
    Some((world(&s), world(&k)))
}

/// The closest points `(on the segment, on the box)` of the segment `p q` and the box
/// `[-h, h]` (its own frame). The squared distance to the box along the segment,
/// `f(t) = Σ_k max(0, |p_k + t d_k| − h_k)²`, is convex and quadratic between the (at most six)
/// values of `t` where the segment crosses a face's plane: each piece is minimised in closed form
/// and the least kept. A segment parallel to a face gives one of its closest pairs.
pub fn segment_box_closest_points(
    p: &Vector3<f64>,
    q: &Vector3<f64>,
    h: &Vector3<f64>,
) -> (Vector3<f64>, Vector3<f64>) {
    let d = q - p;
    // The pieces' ends: 0, the crossings inside (0, 1), 1, in increasing order.
    let mut ends = [0.0f64; 8];
    let mut n = 1;
    for k in 0..3 {
        if d[k] != 0.0 {
            for plane in [-h[k], h[k]] {
                let t = (plane - p[k]) / d[k];
                if t > 0.0 && t < 1.0 {
                    ends[n] = t;
                    n += 1;
                }
            }
        }
    }
    ends[n] = 1.0;
    n += 1;
    ends[..n].sort_unstable_by(f64::total_cmp);
    let excess2 = |t: f64| {
        let x = p + d * t;
        (0..3)
            .map(|k| (x[k].abs() - h[k]).max(0.0).powi(2))
            .sum::<f64>()
    };
    let (mut best_t, mut best) = (0.0, excess2(0.0));
    for w in ends[..n].windows(2) {
        let (t0, t1) = (w[0], w[1]);
        if t1 <= t0 {
            continue;
        }
        // On this piece each axis is below, inside or above the box throughout: the piece is
        // Σ over the outside axes of (p_k − bound_k + t d_k)², minimised at t = −B / A.
        let mid = p + d * (0.5 * (t0 + t1));
        let (mut qa, mut qb) = (0.0, 0.0);
        for k in 0..3 {
            let bound = if mid[k] > h[k] {
                h[k]
            } else if mid[k] < -h[k] {
                -h[k]
            } else {
                continue;
            };
            qa += d[k] * d[k];
            qb += d[k] * (p[k] - bound);
        }
        let t = if qa > 0.0 {
            (-qb / qa).clamp(t0, t1)
        } else {
            t0
        };
        let f = excess2(t);
        if f < best {
            (best_t, best) = (t, f);
        }
    }
    let on_segment = p + d * best_t;
    let on_box = Vector3::new(
        on_segment.x.clamp(-h.x, h.x),
        on_segment.y.clamp(-h.y, h.y),
        on_segment.z.clamp(-h.z, h.z),
    );
    (on_segment, on_box)
}

/// The closest points `(c1, c2)` of the segments `p1 q1` and `p2 q2` (either may be a point):
/// C. Ericson, "Real-Time Collision Detection" (2005), §5.1.9. Parallel segments give one of their
/// closest pairs.
pub fn segment_closest_points(
    p1: &Vector3<f64>,
    q1: &Vector3<f64>,
    p2: &Vector3<f64>,
    q2: &Vector3<f64>,
) -> (Vector3<f64>, Vector3<f64>) {
    const EPS: f64 = 1e-18;
    let (d1, d2, r) = (q1 - p1, q2 - p2, p1 - p2);
    let (a, e, f) = (d1.dot(&d1), d2.dot(&d2), d2.dot(&r));
    let (s, t) = if a <= EPS && e <= EPS {
        (0.0, 0.0)
    } else if a <= EPS {
        (0.0, (f / e).clamp(0.0, 1.0))
    } else {
        let c = d1.dot(&r);
        if e <= EPS {
            ((-c / a).clamp(0.0, 1.0), 0.0)
        } else {
            let b = d1.dot(&d2);
            let denom = a * e - b * b;
            let s = if denom > 0.0 {
                ((b * f - c * e) / denom).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let t = (b * s + f) / e;
            if t < 0.0 {
                ((-c / a).clamp(0.0, 1.0), 0.0)
            } else if t > 1.0 {
                (((b - c) / a).clamp(0.0, 1.0), 1.0)
            } else {
                (s, t)
            }
        }
    };
    (p1 + d1 * s, p2 + d2 * t)
}

/// Vertex `v` (0..8) of a box shape, in the world.
pub(super) fn box_vertex(s: &Shape, v: usize) -> Option<PVec> {
    let Core::Cuboid(c) = &s.core else {
        return None;
    };
    let h = c.half_extents;
    let local = PVec::new(
        if v & 1 == 0 { -h.x } else { h.x },
        if v & 2 == 0 { -h.y } else { h.y },
        if v & 4 == 0 { -h.z } else { h.z },
    );
    Some(s.world.transform_point(local))
}

/// Vertex `v` of box `a` against box `b`: signed distance to `b`, with the normal from the vertex
/// towards `b` (out of `b`'s nearest face when inside).
pub(super) fn vertex_box(a: &Shape, v: usize, b: &Shape, margin: f64) -> Option<Hit> {
    let Core::Cuboid(c) = &b.core else {
        return None;
    };
    let pw = box_vertex(a, v)?;
    let p = b.world.inverse_transform_point(pw);
    let h = c.half_extents;
    let d = PVec::new(p.x.abs() - h.x, p.y.abs() - h.y, p.z.abs() - h.z);
    let (closest, n_local, dist) = if d.x > 0.0 || d.y > 0.0 || d.z > 0.0 {
        let q = p.clamp(-h, h);
        let dist = (q - p).length();
        if dist - a.radius - b.radius > margin {
            return None;
        }
        (q, (q - p) / dist, dist)
    } else {
        // Inside: out through the nearest face; the normal points into the box.
        let (axis, depth) = if d.x >= d.y && d.x >= d.z {
            (0, d.x)
        } else if d.y >= d.z {
            (1, d.y)
        } else {
            (2, d.z)
        };
        let mut q = p;
        let mut n = PVec::ZERO;
        let sgn = if p[axis] >= 0.0 { 1.0 } else { -1.0 };
        q[axis] = sgn * h[axis];
        n[axis] = -sgn;
        (q, n, depth)
    };
    let n = from_pvec(b.world.rotation * n_local);
    let dist = dist - a.radius - b.radius;
    if !(dist.is_finite() && n.iter().all(|x| x.is_finite())) || dist > margin {
        return None;
    }
    let p1 = from_pvec(pw) + n * a.radius;
    let p2 = from_pvec(b.world.transform_point(closest)) - n * b.radius;
    Some(Hit { p1, p2, n, dist })
}
