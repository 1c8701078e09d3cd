//! Race tracks: gates, the built-in tracks, TOML loading and crossing geometry.
//!
//! A gate has a center (m, world), a heading yaw (deg, about world +z) and a square opening
//! (m). Its local x axis `n = (cos yaw, sin yaw, 0)` is the pass direction; local y is
//! `(-sin yaw, cos yaw, 0)`, local z is world z. The frame rim around the opening is
//! `rim` wide (default 0.275 m). docs/DESIGN.md section 4:
//!
//! * **pass**: the segment between two consecutive physics positions crosses the gate plane in
//!   `+x` with the in-plane `l_inf` distance to the center below `opening / 2`;
//! * **collision**: the segment crosses the plane inside the outer rim (`l_inf` in
//!   `[opening/2, opening/2 + rim]`), or crosses backwards (`-x`) through the opening;
//! * crossing a gate that is not the next one forward through its opening is neither.
//!
//! Crossing is tested on the segment, so no speed tunnels through a gate. The vehicle is a
//! point (its arms are not modelled). The world is an axis-aligned box; leaving it or going
//! below its floor (`min[2]`) is a crash.
//!
//! Track TOML (unknown fields are rejected):
//!
//! ```toml
//! name = "my track"
//! [[gates]]
//! center = [0.0, 0.0, 2.0]
//! heading_deg = 0.0
//! # opening = 1.5   rim = 0.275   (optional, per gate)
//! [[gates]]
//! center = [6.0, 0.0, 2.0]
//! heading_deg = 180.0
//! [start]
//! position = [-3.0, 0.0, 0.5]
//! yaw_deg = 0.0
//! [world_box]
//! min = [-10.0, -10.0, 0.05]
//! max = [10.0, 10.0, 6.0]
//! ```

use crate::error::{
    check_finite, check_finite_slice, check_non_negative, check_positive, from_toml, invalid,
    read_toml, validated, Result,
};
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};
use std::path::Path;

fn default_opening() -> f64 {
    1.5
}
fn default_rim() -> f64 {
    0.275
}

/// One race gate.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Gate {
    /// Center (m, world).
    pub center: [f64; 3],
    /// Heading: yaw of the pass direction about world +z (deg).
    pub heading_deg: f64,
    /// Side of the square opening (m). Default 1.5.
    #[serde(default = "default_opening")]
    pub opening: f64,
    /// Width of the frame rim around the opening (m). Default 0.275.
    #[serde(default = "default_rim")]
    pub rim: f64,
}

impl Gate {
    /// A gate with the default 1.5 m opening and 0.275 m rim.
    pub fn new(center: [f64; 3], heading_deg: f64) -> Self {
        Self {
            center,
            heading_deg,
            opening: default_opening(),
            rim: default_rim(),
        }
    }

    /// Center as a vector (m).
    pub fn center_vec(&self) -> Vector3<f64> {
        Vector3::from(self.center)
    }

    /// Pass direction (gate x axis), a unit vector in the horizontal plane.
    pub fn normal(&self) -> Vector3<f64> {
        let (s, c) = self.heading_deg.to_radians().sin_cos();
        Vector3::new(c, s, 0.0)
    }

    /// In-plane horizontal axis (gate y axis).
    pub fn lateral(&self) -> Vector3<f64> {
        let (s, c) = self.heading_deg.to_radians().sin_cos();
        Vector3::new(-s, c, 0.0)
    }

    /// The four inner corners of the opening (m, world), order: (+y,+z), (-y,+z), (-y,-z), (+y,-z)
    /// in gate coordinates (top-left, top-right, bottom-right, bottom-left seen from behind).
    pub fn corners(&self) -> [Vector3<f64>; 4] {
        let h = 0.5 * self.opening;
        let c = self.center_vec();
        let l = self.lateral() * h;
        let u = Vector3::new(0.0, 0.0, h);
        [c + l + u, c - l + u, c - l - u, c + l - u]
    }

    fn validate(&self, field: &str) -> Result<()> {
        check_finite_slice(&format!("{field}.center"), &self.center)?;
        check_finite(&format!("{field}.heading_deg"), self.heading_deg)?;
        check_positive(&format!("{field}.opening"), self.opening)?;
        check_non_negative(&format!("{field}.rim"), self.rim)?;
        Ok(())
    }
}

/// Start pose of a track (evaluation laps begin here, at rest, hover motor speed).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StartPose {
    /// Position (m, world).
    pub position: [f64; 3],
    /// Yaw (deg).
    pub yaw_deg: f64,
}

/// Axis-aligned world box (m); `min[2]` is the floor.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WorldBox {
    /// Lower corner (m).
    pub min: [f64; 3],
    /// Upper corner (m).
    pub max: [f64; 3],
}

impl WorldBox {
    /// Whether `p` is inside (inclusive).
    #[inline]
    pub fn contains(&self, p: &Vector3<f64>) -> bool {
        (0..3).all(|i| p[i] >= self.min[i] && p[i] <= self.max[i])
    }
}

/// The three tracks of the paper, built in (docs/DESIGN.md section 4).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BuiltinTrack {
    /// Split-S: 7 gates incl. the stacked double gate (uzh-rpg/marl-racing `track.yaml`).
    SplitS,
    /// Square: 4 gates on the corners of a 10 m square at z = 2 m (this project's own).
    Square,
    /// Figure-8: 6 gates, crossing at the origin, z = 2 m (this project's own).
    Figure8,
}

/// A race track: an ordered, closed loop of gates with a start pose and a world box.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Track {
    /// Human-readable name.
    pub name: String,
    /// Gates in pass order; after the last comes the first again (laps).
    pub gates: Vec<Gate>,
    /// Start pose.
    pub start: StartPose,
    /// World box.
    pub world_box: WorldBox,
}

impl Track {
    /// One of the built-in tracks.
    pub fn builtin(which: BuiltinTrack) -> Self {
        match which {
            BuiltinTrack::SplitS => Self::split_s(),
            BuiltinTrack::Square => Self::square(),
            BuiltinTrack::Figure8 => Self::figure8(),
        }
    }

    /// A built-in track: `gates` as (center, heading deg), the start pose (position, yaw deg)
    /// and the world box `[min, max]`.
    fn built(
        name: &str,
        gates: &[([f64; 3], f64)],
        (position, yaw_deg): ([f64; 3], f64),
        [min, max]: [[f64; 3]; 2],
    ) -> Self {
        Self {
            name: name.into(),
            gates: gates.iter().map(|(c, h)| Gate::new(*c, *h)).collect(),
            start: StartPose { position, yaw_deg },
            world_box: WorldBox { min, max },
        }
    }

    /// Split-S (docs/DESIGN.md section 4): start (-5.0, 4.7, 0.61) yaw -45 deg, box
    /// x [-10, 14], y [-8, 9], z [0.05, 6] m.
    pub fn split_s() -> Self {
        let g = [
            ([-0.60, -0.86, 3.68], -20.0),
            ([9.00, 6.45, 1.05], 0.0),
            ([8.85, -3.80, 1.05], -130.0),
            ([-4.30, -5.60, 3.40], 180.0),
            ([-4.30, -5.60, 1.42], 0.0),
            ([4.50, -0.45, 1.05], 80.0),
            ([-1.95, 6.81, 1.05], -150.0),
        ];
        let world = [[-10.0, -8.0, 0.05], [14.0, 9.0, 6.0]];
        Self::built("split_s", &g, ([-5.0, 4.7, 0.61], -45.0), world)
    }

    /// Square (docs/DESIGN.md section 4, this project's own layout): corners of a 10 m square at
    /// z = 2 m, counter-clockwise. Start (0, -6.5, 0.5) yaw 0; box x, y [-10, 10], z [0.05, 6].
    pub fn square() -> Self {
        let g = [
            ([5.0, -5.0, 2.0], 45.0),
            ([5.0, 5.0, 2.0], 135.0),
            ([-5.0, 5.0, 2.0], -135.0),
            ([-5.0, -5.0, 2.0], -45.0),
        ];
        let world = [[-10.0, -10.0, 0.05], [10.0, 10.0, 6.0]];
        Self::built("square", &g, ([0.0, -6.5, 0.5], 0.0), world)
    }

    /// Figure-8 (docs/DESIGN.md section 4, this project's own layout): 6 gates at z = 2 m, right loop
    /// counter-clockwise, left loop clockwise. Start (0, -4.5, 0.5) yaw 0; box
    /// x [-12, 12], y [-8, 8], z [0.05, 6].
    pub fn figure8() -> Self {
        let g = [
            ([4.5, -3.5, 2.0], 0.0),
            ([8.0, 0.0, 2.0], 90.0),
            ([4.5, 3.5, 2.0], 180.0),
            ([-4.5, -3.5, 2.0], 180.0),
            ([-8.0, 0.0, 2.0], 90.0),
            ([-4.5, 3.5, 2.0], 0.0),
        ];
        let world = [[-12.0, -8.0, 0.05], [12.0, 8.0, 6.0]];
        Self::built("figure8", &g, ([0.0, -4.5, 0.5], 0.0), world)
    }

    /// Parses a track from TOML and validates it.
    pub fn from_toml_str(s: &str) -> Result<Self> {
        validated(from_toml(s, None)?, Self::validate)
    }

    /// Reads a track TOML file and validates it.
    pub fn from_toml_file(path: impl AsRef<Path>) -> Result<Self> {
        validated(read_toml(path.as_ref())?, Self::validate)
    }

    /// Checks: at least 2 gates, finite numbers, positive openings, non-negative rims,
    /// `min < max` for the box, start inside the box.
    pub fn validate(&self) -> Result<()> {
        if self.gates.len() < 2 {
            return Err(invalid(
                "gates",
                format!("a track needs at least 2 gates, got {}", self.gates.len()),
            ));
        }
        for (i, g) in self.gates.iter().enumerate() {
            g.validate(&format!("gates[{i}]"))?;
        }
        check_finite_slice("start.position", &self.start.position)?;
        check_finite("start.yaw_deg", self.start.yaw_deg)?;
        check_finite_slice("world_box.min", &self.world_box.min)?;
        check_finite_slice("world_box.max", &self.world_box.max)?;
        for i in 0..3 {
            if self.world_box.min[i] >= self.world_box.max[i] {
                return Err(invalid(
                    format!("world_box.min[{i}]"),
                    format!(
                        "must be < world_box.max[{i}] ({}), got {}",
                        self.world_box.max[i], self.world_box.min[i]
                    ),
                ));
            }
        }
        if !self.world_box.contains(&Vector3::from(self.start.position)) {
            return Err(invalid("start.position", "must lie inside world_box"));
        }
        Ok(())
    }
}

/// What a segment did with respect to one gate.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Crossing {
    /// The segment does not cross the gate plane within the outer rim.
    None,
    /// Crossed forward through the opening, at segment fraction `t` in `[0, 1]`.
    Forward {
        /// Fraction of the segment at the crossing.
        t: f64,
    },
    /// Hit the frame, or crossed backwards through the opening, at fraction `t`.
    Collision {
        /// Fraction of the segment at the crossing.
        t: f64,
    },
}

/// A gate with precomputed axes, for fast crossing tests.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GateGeom {
    /// Center (m).
    pub center: Vector3<f64>,
    /// Pass direction (unit).
    pub normal: Vector3<f64>,
    /// In-plane lateral axis (unit).
    pub lateral: Vector3<f64>,
    /// Half the opening (m).
    pub half_opening: f64,
    /// Half the opening plus the rim (m).
    pub half_outer: f64,
    /// Half-width of the pass region for the drone's body (m): `half_opening - body_radius`
    /// ([`GateGeom::for_body`]); equals `half_opening` for a point drone.
    pub pass_half: f64,
    /// Half-width of the collision region for the drone's body (m):
    /// `half_outer + body_radius`; equals `half_outer` for a point drone.
    pub hit_half: f64,
    /// Inner corners (m, world), order of [`Gate::corners`].
    pub corners: [Vector3<f64>; 4],
    /// `normal . center` (m), so the signed distance to the plane is `normal . p - offset`.
    pub offset: f64,
}

impl GateGeom {
    /// Precomputes `gate` for a point drone.
    pub fn new(gate: &Gate) -> Self {
        Self::for_body(gate, 0.0)
    }

    /// Precomputes `gate` for a drone whose body reaches `body_radius` (m, at least 0) from
    /// its centre of mass. At the plane crossing of the centre, a pass needs the in-plane l_inf
    /// distance to the gate's centre below `half_opening - body_radius` (the body clears the
    /// opening's edge), and anything up to `half_outer + body_radius` touches the frame.
    /// This tests the body at the moment its centre crosses the plane. For a crossing square
    /// to the gate and a frame of zero depth it is exact along the frame's edges and
    /// conservative just outside its outer corners (the l_inf square counts a centre up to
    /// `sqrt 2 body_radius` diagonally beyond a corner as touching it); a body that
    /// grazes the rim at a shallow angle before or after that moment is not seen. A radius of
    /// at least half the opening makes every crossing a collision (`RaceEnv::new` refuses
    /// it).
    pub fn for_body(gate: &Gate, body_radius: f64) -> Self {
        let half_opening = 0.5 * gate.opening;
        let half_outer = half_opening + gate.rim;
        Self {
            center: gate.center_vec(),
            normal: gate.normal(),
            lateral: gate.lateral(),
            half_opening,
            half_outer,
            pass_half: half_opening - body_radius,
            hit_half: half_outer + body_radius,
            corners: gate.corners(),
            offset: gate.normal().dot(&gate.center_vec()),
        }
    }

    /// Classifies the segment `p0 -> p1` (m, world) against this gate (module docs).
    /// A segment that ends exactly on the plane counts as crossing; one that starts on it does not,
    /// so consecutive segments never report the same crossing twice.
    #[inline]
    pub fn crossing(&self, p0: &Vector3<f64>, p1: &Vector3<f64>) -> Crossing {
        // the normal is horizontal (gates have a yaw only): two products per end point
        let x0 = self.normal.x * p0.x + self.normal.y * p0.y - self.offset;
        let x1 = self.normal.x * p1.x + self.normal.y * p1.y - self.offset;
        let forward = x0 < 0.0 && x1 >= 0.0;
        let backward = x0 > 0.0 && x1 <= 0.0;
        if !forward && !backward {
            return Crossing::None;
        }
        let d0 = p0 - self.center;
        let d1 = p1 - self.center;
        let t = x0 / (x0 - x1);
        let d = d0 + (d1 - d0) * t;
        let y = d.dot(&self.lateral).abs();
        let z = d.z.abs();
        let linf = y.max(z);
        if linf < self.pass_half {
            if forward {
                Crossing::Forward { t }
            } else {
                Crossing::Collision { t }
            }
        } else if linf <= self.hit_half {
            Crossing::Collision { t }
        } else {
            Crossing::None
        }
    }
}

impl GateGeom {
    /// Whether the segment `p0 -> p1` crosses this gate's plane in the pass direction outside
    /// the frame and clear of it (`hit_half < l_inf <= radius`, in-plane l_inf distance to the
    /// center): a missed gate. Same end-point convention as [`GateGeom::crossing`].
    #[inline]
    pub fn missed(&self, p0: &Vector3<f64>, p1: &Vector3<f64>, radius: f64) -> bool {
        let x0 = self.normal.x * p0.x + self.normal.y * p0.y - self.offset;
        let x1 = self.normal.x * p1.x + self.normal.y * p1.y - self.offset;
        if !(x0 < 0.0 && x1 >= 0.0) {
            return false;
        }
        let t = x0 / (x0 - x1);
        let d = (p0 - self.center) + (p1 - p0) * t;
        let linf = d.dot(&self.lateral).abs().max(d.z.abs());
        linf > self.hit_half && linf <= radius
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    /// Mutation testing (issue 15) found that deleting the `-` of `Gate::lateral` survived: for
    /// axis-aligned headings the flipped axis is still perpendicular. At 30 deg the lateral
    /// axis is `z x normal = (-sin 30, cos 30, 0)`, worked by hand.
    #[test]
    fn gate_lateral_axis_is_z_cross_normal() {
        for heading in [30.0, 135.0, -60.0] {
            let g = Gate::new([0.0, 0.0, 1.0], heading);
            let (s, c) = f64::to_radians(heading).sin_cos();
            assert_relative_eq!(g.normal(), Vector3::new(c, s, 0.0), epsilon = 1e-12);
            assert_relative_eq!(g.lateral(), Vector3::new(-s, c, 0.0), epsilon = 1e-12);
            assert_relative_eq!(
                g.lateral(),
                Vector3::z().cross(&g.normal()),
                epsilon = 1e-12
            );
        }
    }

    /// Mutation testing found `WorldBox::contains` returning `true` survived (no quadsim test
    /// left the box). Inclusive on every face, outside beyond any one of them.
    #[test]
    fn world_box_contains_is_inclusive_per_axis() {
        let b = WorldBox {
            min: [-1.0, -2.0, 0.0],
            max: [1.0, 2.0, 3.0],
        };
        assert!(b.contains(&Vector3::new(0.0, 0.0, 1.0)));
        assert!(
            b.contains(&Vector3::new(1.0, -2.0, 0.0)),
            "faces are inside"
        );
        for k in 0..3 {
            for (edge, step) in [(b.min[k], -1e-9), (b.max[k], 1e-9)] {
                let mut p = Vector3::new(0.0, 0.0, 1.0);
                p[k] = edge + step;
                assert!(!b.contains(&p), "axis {k} at {}", p[k]);
            }
        }
    }

    /// Mutation testing found that deleting any minus sign of the Split-S layout survived: no
    /// test pinned the built-in tracks. Golden values (the layout of `Track::split_s`'s docs,
    /// from the paper's Split-S: gates 4 and 5 stacked at (-4.3, -5.6), the split-S itself);
    /// every gate and the start lie inside the world box.
    #[test]
    fn builtin_track_layouts_are_pinned() {
        // Split-S: the table of docs/DESIGN.md section 4, gate center x, y, z (m), heading (deg)
        let split_s = [
            [-0.60, -0.86, 3.68, -20.0],
            [9.00, 6.45, 1.05, 0.0],
            [8.85, -3.80, 1.05, -130.0],
            [-4.30, -5.60, 3.40, 180.0],
            [-4.30, -5.60, 1.42, 0.0],
            [4.50, -0.45, 1.05, 80.0],
            [-1.95, 6.81, 1.05, -150.0],
        ];
        // Square and Figure-8 as their docs describe them: every gate at z = 2 m, center x,
        // y (m) and heading (deg)
        let at_2m = |gates: &[[f64; 3]]| -> Vec<[f64; 4]> {
            gates.iter().map(|&[x, y, h]| [x, y, 2.0, h]).collect()
        };
        let square = at_2m(&[
            [5.0, -5.0, 45.0],
            [5.0, 5.0, 135.0],
            [-5.0, 5.0, -135.0],
            [-5.0, -5.0, -45.0],
        ]);
        let figure8 = at_2m(&[
            [4.5, -3.5, 0.0],
            [8.0, 0.0, 90.0],
            [4.5, 3.5, 180.0],
            [-4.5, -3.5, 180.0],
            [-8.0, 0.0, 90.0],
            [-4.5, 3.5, 0.0],
        ]);
        // (track, gates, start x, y, z (m) and yaw (deg), world box min and max (m))
        for (t, gates, start, world) in [
            (
                Track::split_s(),
                &split_s[..],
                [-5.0, 4.7, 0.61, -45.0],
                [[-10.0, -8.0, 0.05], [14.0, 9.0, 6.0]],
            ),
            (
                Track::square(),
                &square,
                [0.0, -6.5, 0.5, 0.0],
                [[-10.0, -10.0, 0.05], [10.0, 10.0, 6.0]],
            ),
            (
                Track::figure8(),
                &figure8,
                [0.0, -4.5, 0.5, 0.0],
                [[-12.0, -8.0, 0.05], [12.0, 8.0, 6.0]],
            ),
        ] {
            assert_eq!(t.gates.len(), gates.len(), "{}", t.name);
            for (g, &[x, y, z, h]) in t.gates.iter().zip(gates) {
                assert_eq!((g.center, g.heading_deg), ([x, y, z], h), "{}", t.name);
            }
            let [x, y, z, yaw] = start;
            assert_eq!((t.start.position, t.start.yaw_deg), ([x, y, z], yaw));
            assert_eq!([t.world_box.min, t.world_box.max], world, "{}", t.name);
        }
        for b in [
            BuiltinTrack::SplitS,
            BuiltinTrack::Square,
            BuiltinTrack::Figure8,
        ] {
            let t = Track::builtin(b);
            t.validate().expect("a built-in track validates");
            for g in &t.gates {
                assert!(t.world_box.contains(&g.center_vec()), "{b:?}");
            }
            assert!(
                t.world_box.contains(&Vector3::from(t.start.position)),
                "{b:?}"
            );
        }
    }

    /// Mutation testing found that `<` -> `<=` and `>` -> `>=` in `GateGeom::crossing` survived:
    /// a segment that *starts* on the plane must not cross it (the previous segment, which
    /// ended on it, already did), in either direction, so one pass is counted once.
    #[test]
    fn a_segment_starting_on_the_gate_plane_does_not_cross_it_again() {
        let g = GateGeom::new(&Gate::new([0.0, 0.0, 2.0], 0.0));
        let (before, on, after) = (
            Vector3::new(-0.1, 0.0, 2.0),
            Vector3::new(0.0, 0.0, 2.0),
            Vector3::new(0.1, 0.0, 2.0),
        );
        assert!(matches!(g.crossing(&before, &on), Crossing::Forward { .. }));
        assert_eq!(g.crossing(&on, &after), Crossing::None);
        assert!(matches!(
            g.crossing(&after, &on),
            Crossing::Collision { .. }
        ));
        assert_eq!(g.crossing(&on, &before), Crossing::None);
        // exactly on the opening's edge is the frame: a collision, not a pass
        let (a, b) = (Vector3::new(-0.1, 0.75, 2.0), Vector3::new(0.1, 0.75, 2.0));
        assert!(matches!(g.crossing(&a, &b), Crossing::Collision { .. }));
    }

    /// Mutation testing found that `GateGeom::missed` was checked only for a gate at the origin
    /// heading 0 (where `normal.y` and the plane offset vanish, and a straight segment makes the
    /// interpolation irrelevant). Gate at (3, 4, 2) heading 60 deg; points `c + a n + y l`:
    /// from (a, y) = (-0.2, 1.0) to (0.2, 2.0) the plane is crossed at y = 1.5 (t = 1/2), a miss
    /// for radius 1.6 but not 1.4; through the opening, backwards or starting on the plane, no
    /// miss.
    #[test]
    fn missed_gate_at_an_oblique_heading_interpolates_the_crossing() {
        let oblique = Gate::new([3.0, 4.0, 2.0], 60.0);
        let g = GateGeom::new(&oblique);
        let (n, l, c) = (oblique.normal(), oblique.lateral(), oblique.center_vec());
        let at = |a: f64, y: f64| c + n * a + l * y;
        let (p0, p1) = (at(-0.2, 1.0), at(0.2, 2.0));
        assert!(g.missed(&p0, &p1, 1.6));
        assert!(!g.missed(&p0, &p1, 1.4), "the crossing is at y = 1.5");
        assert!(!g.missed(&p1, &p0, 1.6), "backwards");
        assert!(
            !g.missed(&at(-0.2, 0.1), &at(0.2, 0.1), 5.0),
            "through the opening"
        );
        // on the plane exactly (heading 0 at the origin: no round-off in the plane distance)
        let g0 = gate();
        let on = Vector3::new(0.0, 1.5, 2.0);
        assert!(
            !g0.missed(&on, &Vector3::new(0.2, 1.5, 2.0), 5.0),
            "starts on the plane"
        );
        assert!(
            g0.missed(&Vector3::new(-0.2, 1.5, 2.0), &on, 5.0),
            "ends on it"
        );
        // on the outer edge of the rim is a collision, not a miss
        let edge = g0.half_outer;
        let (a, b) = (Vector3::new(-0.1, edge, 2.0), Vector3::new(0.1, edge, 2.0));
        assert!(!g0.missed(&a, &b, 5.0), "on the rim's outer edge");
    }

    /// Mutation testing found that swapping signs in `Gate::corners` survived. For a 2 m
    /// opening at (1, 2, 3) heading 90 deg (lateral = -x) the corners are, in the documented
    /// order (+y,+z), (-y,+z), (-y,-z), (+y,-z): (0, 2, 4), (2, 2, 4), (2, 2, 2), (0, 2, 2).
    #[test]
    fn gate_corners_by_hand() {
        let mut g = Gate::new([1.0, 2.0, 3.0], 90.0);
        g.opening = 2.0;
        let want = [
            Vector3::new(0.0, 2.0, 4.0),
            Vector3::new(2.0, 2.0, 4.0),
            Vector3::new(2.0, 2.0, 2.0),
            Vector3::new(0.0, 2.0, 2.0),
        ];
        for (c, w) in g.corners().iter().zip(want) {
            assert_relative_eq!(*c, w, epsilon = 1e-12);
        }
    }

    #[test]
    fn a_forward_crossing_beside_the_frame_is_a_miss_within_the_radius() {
        let g = gate();
        // 1.3 m beside the center (outside the 1.025 m outer half-width): missed at radius 5.
        let (a, b) = (Vector3::new(-0.1, 1.3, 2.0), Vector3::new(0.1, 1.3, 2.0));
        assert_eq!(g.crossing(&a, &b), Crossing::None);
        assert!(g.missed(&a, &b, 5.0));
        assert!(!g.missed(&a, &b, 1.2), "beyond the radius");
        assert!(!g.missed(&b, &a, 5.0), "backwards is not a miss");
        // Through the opening or the rim is not a miss (those are a pass / a collision).
        assert!(!g.missed(
            &Vector3::new(-0.1, 0.0, 2.0),
            &Vector3::new(0.1, 0.0, 2.0),
            5.0
        ));
        assert!(!g.missed(
            &Vector3::new(-0.1, 0.9, 2.0),
            &Vector3::new(0.1, 0.9, 2.0),
            5.0
        ));
    }

    fn gate() -> GateGeom {
        GateGeom::new(&Gate::new([0.0, 0.0, 2.0], 0.0))
    }

    /// A body of radius 0.2 m, gate at (0, 0, 2) heading 0 (opening 1.5 m, rim 0.275 m): a
    /// crossing at lateral offset y passes for y < 0.75 - 0.2 = 0.55, hits the frame for
    /// 0.55 <= y <= 1.025 + 0.2 = 1.225 (in y or in z), and beyond that is a miss; a point
    /// drone passes at 0.6 and misses at 1.1, where the body hits.
    #[test]
    fn a_body_must_clear_the_frame_by_its_radius() {
        let raw = Gate::new([0.0, 0.0, 2.0], 0.0);
        let (point, body) = (GateGeom::new(&raw), GateGeom::for_body(&raw, 0.2));
        let cross = |y: f64, z: f64| {
            (
                Vector3::new(-0.1, y, 2.0 + z),
                Vector3::new(0.1, y, 2.0 + z),
            )
        };
        let (a, b) = cross(0.54, 0.0);
        assert!(matches!(body.crossing(&a, &b), Crossing::Forward { .. }));
        for (y, z) in [
            (0.56, 0.0),
            (0.0, -0.56),
            (0.6, 0.6),
            (1.2, 0.0),
            (0.0, 1.22),
        ] {
            let (a, b) = cross(y, z);
            assert!(
                matches!(body.crossing(&a, &b), Crossing::Collision { .. }),
                "({y}, {z})"
            );
            assert!(
                !body.missed(&a, &b, 5.0),
                "({y}, {z}) hits, it does not miss"
            );
        }
        let (a, b) = cross(0.6, 0.0);
        assert!(matches!(point.crossing(&a, &b), Crossing::Forward { .. }));
        let (a, b) = cross(1.1, 0.0);
        assert_eq!(point.crossing(&a, &b), Crossing::None);
        assert!(point.missed(&a, &b, 5.0));
        let (a, b) = cross(1.23, 0.0);
        assert_eq!(body.crossing(&a, &b), Crossing::None);
        assert!(body.missed(&a, &b, 5.0));
        assert_relative_eq!(body.pass_half, 0.55, epsilon = 1e-12);
        assert_relative_eq!(body.hit_half, 1.225, epsilon = 1e-12);
    }

    #[test]
    fn pass_through_center() {
        let g = gate();
        let c = g.crossing(&Vector3::new(-0.1, 0.0, 2.0), &Vector3::new(0.3, 0.0, 2.0));
        assert_eq!(c, Crossing::Forward { t: 0.25 });
    }

    #[test]
    fn fast_crossing_between_two_physics_steps_is_caught() {
        // 20 m/s at 1 ms: 2 cm per step; at 100 m/s and 20 ms the segment is 2 m long and
        // neither end point is near the plane.
        let g = gate();
        let c = g.crossing(&Vector3::new(-1.0, 0.1, 2.2), &Vector3::new(1.0, 0.1, 2.2));
        assert_eq!(c, Crossing::Forward { t: 0.5 });
    }

    #[test]
    fn frame_and_backwards_are_collisions_outside_is_nothing() {
        let g = gate();
        // y = 0.85: inside the rim (0.75 .. 1.025)
        let c = g.crossing(
            &Vector3::new(-0.1, 0.85, 2.0),
            &Vector3::new(0.1, 0.85, 2.0),
        );
        assert!(matches!(c, Crossing::Collision { .. }));
        // z offset 0.8 above center: top bar
        let c = g.crossing(&Vector3::new(-0.1, 0.0, 2.8), &Vector3::new(0.1, 0.0, 2.8));
        assert!(matches!(c, Crossing::Collision { .. }));
        let c = g.crossing(&Vector3::new(0.1, 0.0, 2.0), &Vector3::new(-0.1, 0.0, 2.0));
        assert!(matches!(c, Crossing::Collision { .. }));
        let c = g.crossing(&Vector3::new(-0.1, 1.2, 2.0), &Vector3::new(0.1, 1.2, 2.0));
        assert_eq!(c, Crossing::None);
        // no crossing at all
        let c = g.crossing(&Vector3::new(-0.5, 0.0, 2.0), &Vector3::new(-0.1, 0.0, 2.0));
        assert_eq!(c, Crossing::None);
    }

    #[test]
    fn rotated_gate_uses_its_heading() {
        // heading 90: pass direction +y
        let g = GateGeom::new(&Gate::new([1.0, 1.0, 1.0], 90.0));
        let c = g.crossing(&Vector3::new(1.2, 0.5, 1.0), &Vector3::new(1.2, 1.5, 1.0));
        match c {
            // cos(90 deg) is 6e-17, not 0: t is 0.5 up to round-off
            Crossing::Forward { t } => assert!((t - 0.5).abs() < 1e-12, "{t}"),
            other => panic!("expected a pass, got {other:?}"),
        }
        // crosses the plane y = 1 at x = 3, 2 m beside the gate
        let c = g.crossing(&Vector3::new(2.5, 0.9, 1.0), &Vector3::new(3.5, 1.1, 1.0));
        assert_eq!(c, Crossing::None);
    }

    #[test]
    fn builtins_validate() {
        for b in [
            BuiltinTrack::SplitS,
            BuiltinTrack::Square,
            BuiltinTrack::Figure8,
        ] {
            Track::builtin(b).validate().unwrap();
        }
        assert_eq!(Track::split_s().gates.len(), 7);
    }

    #[test]
    fn bad_tracks_give_errors_naming_the_field() {
        let one_gate = "name = \"a\"\n[[gates]]\ncenter = [0.0, 0.0, 1.0]\nheading_deg = 0.0\n[start]\nposition = [0.0, 0.0, 0.5]\nyaw_deg = 0.0\n[world_box]\nmin = [-5.0, -5.0, 0.0]\nmax = [5.0, 5.0, 5.0]\n";
        let e = Track::from_toml_str(one_gate).unwrap_err().to_string();
        assert!(e.contains("at least 2 gates"), "{e}");
        let two = one_gate.replace(
            "[start]",
            "[[gates]]\ncenter = [3.0, 0.0, 1.0]\nheading_deg = 0.0\nopening = 0.0\n[start]",
        );
        let e = Track::from_toml_str(&two).unwrap_err().to_string();
        assert!(e.contains("gates[1].opening"), "{e}");
        let nan = two
            .replace("opening = 0.0", "")
            .replace("[3.0, 0.0, 1.0]", "[3.0, nan, 1.0]");
        let e = Track::from_toml_str(&nan).unwrap_err().to_string();
        assert!(e.contains("gates[1].center[1]"), "{e}");
        let unknown = two.replace("opening = 0.0", "widht = 2.0");
        let e = Track::from_toml_str(&unknown).unwrap_err().to_string();
        assert!(e.contains("widht"), "{e}");
        let ok = two.replace("opening = 0.0", "");
        Track::from_toml_str(&ok).unwrap();
    }
}
