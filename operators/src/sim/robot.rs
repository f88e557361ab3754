//! A fixed-base robot as a kinematic tree, loaded from URDF (urdf-rs): the input of the
//! dynamics ([`super::dynamics`]), of the rapier multibody ([`super::franka`]) and of the camera.
//!
//! Links joined by fixed joints are merged into one body (inertia and shapes moved into the
//! body frame, named frames kept), as pinocchio does, so a body is "the link a movable joint
//! moves". Units: metres, kilograms, radians.

use std::collections::HashMap;
use std::path::Path;

use nalgebra::{Isometry3, Matrix3, Translation3, Unit, UnitQuaternion, Vector3};

use crate::core::error::{Error, Location, Result};

/// The Franka Panda description shipped in `data/robots/panda.urdf`.
pub const PANDA_URDF: &str = include_str!("../../../data/robots/panda.urdf");

/// How a joint moves its body.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JointKind {
    /// Rotation about the axis (radians).
    Revolute,
    /// Translation along the axis (metres).
    Prismatic,
}

/// Mass, centre of mass and rotational inertia about the centre of mass, in a body's frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Inertia {
    /// kg.
    pub mass: f64,
    /// Centre of mass, m.
    pub com: Vector3<f64>,
    /// Inertia tensor about `com`, kg m².
    pub rotational: Matrix3<f64>,
}

impl Inertia {
    /// Zero mass.
    pub fn zero() -> Self {
        Self { mass: 0.0, com: Vector3::zeros(), rotational: Matrix3::zeros() }
    }

    /// This inertia expressed in a parent frame where the body frame sits at `pose`.
    pub fn transformed(&self, pose: &Isometry3<f64>) -> Self {
        let r = pose.rotation.to_rotation_matrix();
        Self { mass: self.mass, com: (pose * nalgebra::Point3::from(self.com)).coords, rotational: r * self.rotational * r.transpose() }
    }

    /// The combined inertia of two bodies in the same frame (parallel-axis theorem).
    pub fn merged(&self, other: &Self) -> Self {
        let mass = self.mass + other.mass;
        if mass <= 0.0 {
            return Self::zero();
        }
        let com = (self.com * self.mass + other.com * other.mass) / mass;
        let shift = |i: &Self| {
            let d = i.com - com;
            i.rotational + i.mass * (Matrix3::identity() * d.norm_squared() - d * d.transpose())
        };
        Self { mass, com, rotational: shift(self) + shift(other) }
    }
}

/// A collision (and rendering) primitive.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Geometry {
    /// Full side lengths, m.
    Box {
        /// x, y, z sizes.
        size: Vector3<f64>,
    },
    /// Axis along the shape's z (URDF convention).
    Cylinder {
        /// m.
        radius: f64,
        /// Full length, m.
        length: f64,
    },
    /// A ball.
    Sphere {
        /// m.
        radius: f64,
    },
}

/// A primitive placed in a body frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Shape {
    /// Pose of the shape in the body frame.
    pub pose: Isometry3<f64>,
    /// The primitive.
    pub geometry: Geometry,
}

/// A movable joint and the body it moves.
#[derive(Debug, Clone, PartialEq)]
pub struct Joint {
    /// URDF joint name.
    pub name: String,
    /// URDF name of the (first) link it moves.
    pub link: String,
    /// Revolute or prismatic.
    pub kind: JointKind,
    /// The parent body: `None` for the base, else an index into [`RobotModel::joints`] (always
    /// smaller than this joint's).
    pub parent: Option<usize>,
    /// Joint frame in the parent body's frame at q = 0.
    pub origin: Isometry3<f64>,
    /// Motion axis in the joint frame (unit).
    pub axis: Unit<Vector3<f64>>,
    /// Position limits.
    pub lower: f64,
    /// Position limits.
    pub upper: f64,
    /// Velocity limit (rad/s or m/s).
    pub velocity: f64,
    /// Torque or force limit (N m or N).
    pub effort: f64,
    /// The moved body (merged with its fixed children), in the joint frame.
    pub inertia: Inertia,
    /// Shapes of the moved body, in the joint frame.
    pub shapes: Vec<Shape>,
}

/// A named frame fixed to a body.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// `None`: the base.
    pub body: Option<usize>,
    /// Frame pose in the body frame.
    pub pose: Isometry3<f64>,
}

/// A fixed-base kinematic tree.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotModel {
    /// URDF robot name.
    pub name: String,
    /// Movable joints, parents before children; joint i moves body i.
    pub joints: Vec<Joint>,
    /// The base body's inertia (fixed to the world; used by nothing dynamic).
    pub base_inertia: Inertia,
    /// Shapes fixed to the base.
    pub base_shapes: Vec<Shape>,
    /// Every URDF link as a frame on its body, by link name.
    pub frames: HashMap<String, Frame>,
}

impl RobotModel {
    /// The Franka Panda of `data/robots/panda.urdf`.
    pub fn panda() -> Self {
        Self::from_urdf_str(PANDA_URDF, "data/robots/panda.urdf").expect("the shipped panda.urdf is valid")
    }

    /// Loads a URDF file.
    pub fn from_urdf_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        Self::from_urdf_str(&text, &path.display().to_string())
    }

    /// Parses URDF text; `source` names it in errors.
    pub fn from_urdf_str(text: &str, source: &str) -> Result<Self> {
        let bad = |what: String| Error::data(Location::file(source), what);
        let urdf = urdf_rs::read_from_string(text).map_err(|e| bad(format!("not a valid URDF: {e}")))?;
        let links: HashMap<&str, &urdf_rs::Link> = urdf.links.iter().map(|l| (l.name.as_str(), l)).collect();
        let mut children: HashMap<&str, Vec<&urdf_rs::Joint>> = HashMap::new();
        let mut has_parent = std::collections::HashSet::new();
        for j in &urdf.joints {
            for end in [&j.parent.link, &j.child.link] {
                if !links.contains_key(end.as_str()) {
                    return Err(bad(format!("joint '{}' names link '{end}', which the file does not define", j.name)));
                }
            }
            if !has_parent.insert(j.child.link.as_str()) {
                return Err(bad(format!("link '{}' has two parent joints", j.child.link)));
            }
            children.entry(j.parent.link.as_str()).or_default().push(j);
        }
        let roots: Vec<&str> = urdf.links.iter().map(|l| l.name.as_str()).filter(|n| !has_parent.contains(n)).collect();
        let [root] = roots[..] else {
            return Err(bad(format!("expected one root link, found {roots:?}")));
        };

        let mut model =
            RobotModel { name: urdf.name.clone(), joints: Vec::new(), base_inertia: Inertia::zero(), base_shapes: Vec::new(), frames: HashMap::new() };
        // Depth-first, carrying (link, body, link pose in the body frame).
        let mut stack = vec![(root, None::<usize>, Isometry3::identity())];
        while let Some((name, body, in_body)) = stack.pop() {
            let link = links[name];
            let inertia = link_inertia(link).transformed(&in_body);
            let shapes = link.collision.iter().map(|c| shape(c, source, name).map(|s| Shape { pose: in_body * s.pose, ..s })).collect::<Result<Vec<_>>>()?;
            match body {
                None => {
                    model.base_inertia = model.base_inertia.merged(&inertia);
                    model.base_shapes.extend(shapes);
                }
                Some(b) => {
                    let j = &mut model.joints[b];
                    j.inertia = j.inertia.merged(&inertia);
                    j.shapes.extend(shapes);
                }
            }
            model.frames.insert(name.to_string(), Frame { body, pose: in_body });
            // Joints are numbered in file order; children are visited in file order too.
            let mut visit = Vec::new();
            for joint in children.get(name).map(Vec::as_slice).unwrap_or_default() {
                let origin = in_body * pose(&joint.origin);
                let kind = match joint.joint_type {
                    urdf_rs::JointType::Fixed => {
                        visit.push((joint.child.link.as_str(), body, origin));
                        continue;
                    }
                    urdf_rs::JointType::Revolute | urdf_rs::JointType::Continuous => JointKind::Revolute,
                    urdf_rs::JointType::Prismatic => JointKind::Prismatic,
                    ref other => return Err(bad(format!("joint '{}': type {other:?} is not supported (revolute, continuous, prismatic, fixed)", joint.name))),
                };
                let axis = Vector3::from(joint.axis.xyz.0);
                let axis = Unit::try_new(axis, 1e-9).ok_or_else(|| bad(format!("joint '{}': zero axis", joint.name)))?;
                let (lower, upper) = match joint.joint_type {
                    urdf_rs::JointType::Continuous => (f64::NEG_INFINITY, f64::INFINITY),
                    _ => (joint.limit.lower, joint.limit.upper),
                };
                if lower > upper {
                    return Err(bad(format!("joint '{}': lower limit {lower} above upper {upper}", joint.name)));
                }
                model.joints.push(Joint {
                    name: joint.name.clone(),
                    link: joint.child.link.clone(),
                    kind,
                    parent: body,
                    origin,
                    axis,
                    lower,
                    upper,
                    velocity: joint.limit.velocity,
                    effort: joint.limit.effort,
                    inertia: Inertia::zero(),
                    shapes: Vec::new(),
                });
                visit.push((joint.child.link.as_str(), Some(model.joints.len() - 1), Isometry3::identity()));
            }
            stack.extend(visit.into_iter().rev());
        }
        debug_assert!(model.joints.iter().enumerate().all(|(i, j)| j.parent.is_none_or(|p| p < i)));
        Ok(model)
    }

    /// Number of movable joints (the length of q).
    pub fn dof(&self) -> usize {
        self.joints.len()
    }

    /// Index of the joint named `name`.
    pub fn joint_index(&self, name: &str) -> Option<usize> {
        self.joints.iter().position(|j| j.name == name)
    }

    /// The frame of link `name`.
    pub fn frame(&self, name: &str) -> Result<&Frame> {
        self.frames.get(name).ok_or_else(|| Error::Config(format!("robot '{}' has no link named '{name}'", self.name)))
    }
}

fn pose(p: &urdf_rs::Pose) -> Isometry3<f64> {
    let [x, y, z] = p.xyz.0;
    let [r, pi, yaw] = p.rpy.0;
    Isometry3::from_parts(Translation3::new(x, y, z), UnitQuaternion::from_euler_angles(r, pi, yaw))
}

fn link_inertia(link: &urdf_rs::Link) -> Inertia {
    let i = &link.inertial.inertia;
    let rotational = Matrix3::new(i.ixx, i.ixy, i.ixz, i.ixy, i.iyy, i.iyz, i.ixz, i.iyz, i.izz);
    Inertia { mass: link.inertial.mass.value, com: Vector3::zeros(), rotational }.transformed(&pose(&link.inertial.origin))
}

fn shape(c: &urdf_rs::Collision, source: &str, link: &str) -> Result<Shape> {
    let geometry = match &c.geometry {
        urdf_rs::Geometry::Box { size } => Geometry::Box { size: Vector3::from(size.0) },
        urdf_rs::Geometry::Cylinder { radius, length } => Geometry::Cylinder { radius: *radius, length: *length },
        urdf_rs::Geometry::Sphere { radius } => Geometry::Sphere { radius: *radius },
        other => {
            return Err(Error::data(Location::file(source), format!("link '{link}': collision geometry {other:?} is not supported (box, cylinder, sphere)")));
        }
    };
    Ok(Shape { pose: pose(&c.origin), geometry })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn panda_has_nine_joints_and_merged_hand() {
        let m = RobotModel::panda();
        assert_eq!(m.dof(), 9);
        assert_eq!(m.joints[7].name, "panda_finger_joint1");
        assert_eq!(m.joints[7].parent, Some(6));
        // The hand (0.73 kg) is merged into link 7's body.
        assert!((m.joints[6].inertia.mass - (0.735522 + 0.73)).abs() < 1e-9);
        let tcp = m.frame("panda_tcp").unwrap();
        assert_eq!(tcp.body, Some(6));
        assert!((tcp.pose.translation.vector.z - (0.107 + 0.1034)).abs() < 1e-12);
    }

    #[test]
    fn merging_matches_parallel_axis() {
        // Two point masses of 1 kg at x = -1 and x = +1: I_yy = I_zz = 2 about the middle.
        let p = |x: f64| Inertia { mass: 1.0, com: Vector3::new(x, 0.0, 0.0), rotational: Matrix3::zeros() };
        let m = p(-1.0).merged(&p(1.0));
        assert_eq!(m.com, Vector3::zeros());
        assert!((m.rotational - Matrix3::from_diagonal(&Vector3::new(0.0, 2.0, 2.0))).norm() < 1e-12);
    }

    #[test]
    fn bad_urdf_names_the_problem() {
        let e = RobotModel::from_urdf_str(
            "<robot name='r'><link name='a'/><joint name='j' type='revolute'><parent link='a'/><child link='b'/></joint></robot>",
            "x.urdf",
        )
        .unwrap_err();
        assert!(e.to_string().contains("x.urdf") && e.to_string().contains("'b'"), "{e}");
    }
}
