//! The objects of the scenes: the ten LIBERO-Object groceries, LIBERO-Spatial's bowls, plates,
//! ramekin, cookie box and cabinet, a basket, a drawer and a caddy. Each is a set of primitive
//! parts (convex collision shapes that are also what is drawn), a mass and a colour. Sizes are
//! real-world sizes scaled so a PiPER (70 mm gripper stroke) can grasp the groceries across their
//! narrow side; masses are the products' filled masses scaled by the same volume factor.

use serde::{Deserialize, Serialize};

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum Shape {
    /// Half extents, m.
    Cuboid([f32; 3]),
    /// Axis = local Z.
    Cylinder { radius: f32, half_height: f32 },
}

/// One part: a shape at an offset (m) and yaw (rad) in the object's frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Part {
    pub shape: Shape,
    pub offset: [f32; 3],
    pub yaw: f32,
}

impl Part {
    fn cuboid(h: [f32; 3], offset: [f32; 3]) -> Self {
        Self { shape: Shape::Cuboid(h), offset, yaw: 0.0 }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize, PartialOrd, Ord)]
#[serde(rename_all = "snake_case")]
pub enum Kind {
    AlphabetSoup,
    CreamCheese,
    SaladDressing,
    BbqSauce,
    Ketchup,
    TomatoSauce,
    Butter,
    Milk,
    ChocolatePudding,
    OrangeJuice,
    Basket,
    BlackBowl,
    Plate,
    Ramekin,
    CookieBox,
    Cabinet,
    Drawer,
    Caddy,
}

/// How the object takes part in physics.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Body {
    Dynamic,
    /// Never moves (furniture).
    Fixed,
}

#[derive(Clone, Debug)]
pub struct ObjectSpec {
    pub kind: Kind,
    /// The words instructions use for it.
    pub noun: &'static str,
    pub parts: Vec<Part>,
    pub mass_kg: f32,
    pub color: [f32; 3],
    pub body: Body,
    /// Coulomb friction of its surfaces.
    pub friction: f32,
}

/// Bowl walls: thin enough for a rim grasp.
const WALL: f32 = 0.006;
/// Box walls and floors: thick enough that a dropped object cannot tunnel through at dt 1/240.
const BOX_WALL: f32 = 0.012;

/// An open box (floor + 4 walls) of outer half extents `h`, with an optional divider across x = 0.
fn open_box(h: [f32; 3], divider: bool) -> Vec<Part> {
    let [hx, hy, hz] = h;
    let w = BOX_WALL / 2.0;
    let mut p = vec![
        Part::cuboid([hx, hy, w], [0.0, 0.0, w]),
        Part::cuboid([w, hy, hz], [hx - w, 0.0, hz]),
        Part::cuboid([w, hy, hz], [-hx + w, 0.0, hz]),
        Part::cuboid([hx, w, hz], [0.0, hy - w, hz]),
        Part::cuboid([hx, w, hz], [0.0, -hy + w, hz]),
    ];
    if divider {
        p.push(Part::cuboid([w, hy, hz * 0.8], [0.0, 0.0, hz * 0.8]));
    }
    p
}

/// A bowl as a floor disc and a ring of wall segments (convex parts).
fn bowl(radius: f32, height: f32) -> Vec<Part> {
    let n = 12;
    let seg = std::f32::consts::TAU * radius / n as f32 / 2.0 + 0.001;
    let mut p = vec![Part {
        shape: Shape::Cylinder { radius: radius * 0.8, half_height: BOX_WALL / 2.0 },
        offset: [0.0, 0.0, BOX_WALL / 2.0],
        yaw: 0.0,
    }];
    for k in 0..n {
        let a = k as f32 / n as f32 * std::f32::consts::TAU;
        let r = radius - WALL / 2.0;
        p.push(Part {
            shape: Shape::Cuboid([WALL / 2.0, seg, height / 2.0]),
            offset: [r * a.cos(), r * a.sin(), height / 2.0],
            yaw: a,
        });
    }
    p
}

/// How far an open drawer is pulled out of its cabinet, toward the robot (-x), m.
pub const DRAWER_TRAVEL: f32 = 0.17;

/// A cabinet 0.22 x 0.20 x 0.10 m: a top slab on two side walls and a back wall, with a cavity
/// 0.07 m high at the front where a drawer slides.
fn cabinet() -> Vec<Part> {
    vec![
        Part::cuboid([0.11, 0.10, 0.015], [0.0, 0.0, 0.085]),
        Part::cuboid([0.11, 0.005, 0.035], [0.0, 0.095, 0.035]),
        Part::cuboid([0.11, 0.005, 0.035], [0.0, -0.095, 0.035]),
        Part::cuboid([0.005, 0.09, 0.035], [0.105, 0.0, 0.035]),
    ]
}

fn cyl(radius: f32, height: f32) -> Vec<Part> {
    vec![Part {
        shape: Shape::Cylinder { radius, half_height: height / 2.0 },
        offset: [0.0, 0.0, height / 2.0],
        yaw: 0.0,
    }]
}

fn block(x: f32, y: f32, z: f32) -> Vec<Part> {
    vec![Part::cuboid([x / 2.0, y / 2.0, z / 2.0], [0.0, 0.0, z / 2.0])]
}

impl Kind {
    pub const GROCERIES: [Kind; 10] = [
        Kind::AlphabetSoup,
        Kind::CreamCheese,
        Kind::SaladDressing,
        Kind::BbqSauce,
        Kind::Ketchup,
        Kind::TomatoSauce,
        Kind::Butter,
        Kind::Milk,
        Kind::ChocolatePudding,
        Kind::OrangeJuice,
    ];

    pub fn spec(self) -> ObjectSpec {
        use Kind::*;
        let (noun, parts, mass_kg, color, body): (&str, Vec<Part>, f32, [f32; 3], Body) = match self
        {
            AlphabetSoup => {
                ("alphabet soup", cyl(0.026, 0.075), 0.20, [0.80, 0.12, 0.10], Body::Dynamic)
            }
            CreamCheese => (
                "cream cheese",
                block(0.075, 0.042, 0.030),
                0.10,
                [0.85, 0.85, 0.92],
                Body::Dynamic,
            ),
            SaladDressing => {
                ("salad dressing", cyl(0.022, 0.120), 0.18, [0.90, 0.75, 0.30], Body::Dynamic)
            }
            BbqSauce => ("bbq sauce", cyl(0.022, 0.110), 0.18, [0.35, 0.15, 0.08], Body::Dynamic),
            Ketchup => {
                ("ketchup", block(0.050, 0.036, 0.115), 0.17, [0.75, 0.05, 0.05], Body::Dynamic)
            }
            TomatoSauce => {
                ("tomato sauce", cyl(0.027, 0.065), 0.18, [0.90, 0.35, 0.15], Body::Dynamic)
            }
            Butter => {
                ("butter", block(0.080, 0.040, 0.032), 0.11, [0.98, 0.90, 0.45], Body::Dynamic)
            }
            Milk => ("milk", block(0.046, 0.046, 0.110), 0.20, [0.95, 0.95, 0.95], Body::Dynamic),
            ChocolatePudding => (
                "chocolate pudding",
                block(0.065, 0.044, 0.028),
                0.09,
                [0.40, 0.22, 0.12],
                Body::Dynamic,
            ),
            OrangeJuice => (
                "orange juice",
                block(0.046, 0.046, 0.120),
                0.21,
                [0.98, 0.55, 0.05],
                Body::Dynamic,
            ),
            Basket => (
                "basket",
                open_box([0.100, 0.090, 0.035], false),
                0.40,
                [0.60, 0.45, 0.25],
                Body::Dynamic,
            ),
            BlackBowl => {
                ("black bowl", bowl(0.050, 0.040), 0.15, [0.06, 0.06, 0.07], Body::Dynamic)
            }
            Plate => ("plate", cyl(0.075, 0.010), 0.20, [0.92, 0.92, 0.88], Body::Dynamic),
            Ramekin => ("ramekin", bowl(0.036, 0.035), 0.12, [0.95, 0.95, 0.97], Body::Dynamic),
            CookieBox => {
                ("cookie box", block(0.140, 0.080, 0.040), 0.15, [0.20, 0.35, 0.75], Body::Dynamic)
            }
            Cabinet => ("wooden cabinet", cabinet(), 5.0, [0.55, 0.38, 0.22], Body::Fixed),
            // Slides in the cabinet's cavity; open = pulled 0.14 m toward the robot (see `DRAWER_TRAVEL`).
            Drawer => (
                "drawer",
                open_box([0.085, 0.085, 0.030], false),
                0.3,
                [0.70, 0.55, 0.35],
                Body::Fixed,
            ),
            Caddy => (
                "caddy",
                open_box([0.090, 0.090, 0.035], true),
                0.30,
                [0.30, 0.55, 0.35],
                Body::Dynamic,
            ),
        };
        ObjectSpec { kind: self, noun, parts, mass_kg, color, body, friction: 0.9 }
    }
}

impl ObjectSpec {
    /// Axis-aligned half extents of the whole object in its frame (yaw 0), and its height.
    pub fn half_extents(&self) -> [f32; 3] {
        let mut lo = [f32::MAX; 3];
        let mut hi = [f32::MIN; 3];
        for p in &self.parts {
            let (hx, hy, hz) = match p.shape {
                Shape::Cuboid([x, y, z]) => {
                    let (c, s) = (p.yaw.cos().abs(), p.yaw.sin().abs());
                    (x * c + y * s, x * s + y * c, z)
                }
                Shape::Cylinder { radius, half_height } => (radius, radius, half_height),
            };
            for (i, h) in [hx, hy, hz].into_iter().enumerate() {
                lo[i] = lo[i].min(p.offset[i] - h);
                hi[i] = hi[i].max(p.offset[i] + h);
            }
        }
        std::array::from_fn(|i| (hi[i] - lo[i]) / 2.0)
    }

    pub fn height(&self) -> f32 {
        self.half_extents()[2] * 2.0
    }

    /// Is this a container whose inside counts for `In`?
    pub fn is_container(&self) -> bool {
        matches!(
            self.kind,
            Kind::Basket | Kind::Drawer | Kind::Caddy | Kind::BlackBowl | Kind::Ramekin
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn groceries_fit_the_gripper_and_have_distinct_nouns() {
        let mut nouns = std::collections::HashSet::new();
        for k in Kind::GROCERIES {
            let s = k.spec();
            let h = s.half_extents();
            // Grasped across the narrow horizontal side: it must fit the 70 mm stroke with margin.
            assert!(2.0 * h[0].min(h[1]) < 0.060, "{:?} is {h:?}", k);
            assert!(s.mass_kg > 0.05 && s.mass_kg < 0.5);
            assert!(nouns.insert(s.noun));
        }
        let b = Kind::Basket.spec().half_extents();
        assert!((b[0] - 0.100).abs() < 1e-6 && (b[2] - 0.035).abs() < 1e-6, "{b:?}");
    }
}
