//! The physics drop in rapier3d: objects fall into the bin and settle.
//!
//! The bin (floor and four walls, [`crate::shapes::bin_parts`], made thick outwards and downwards so
//! nothing tunnels through) is one fixed body; every object is a dynamic body with one compound
//! collider of its convex parts ([`crate::shapes::parts`]), cylinders replaced by circumscribed
//! 16-sided prisms (a smooth cylinder rolls and rocks for ever in rapier; see `collision_shape`).
//! Objects are released one by one, in random orientations, at the lowest of a few random spots
//! whose bounding box clears the walls and everything already in the bin, so even the 50th falls
//! only a short way; a release that would start high above the walls waits while bodies below are
//! still moving. The world is stepped with a fixed time step until every body is at rest. An object
//! that falls out, comes to rest outside the bin's inner footprint (on a wall's rim, say), or is
//! pressed into a neighbour or the bin deeper than [`DropConfig::max_penetration_m`] on the true
//! geometry (a pile's weight does that to soft contacts now and then), is taken out and dropped
//! again from a new pose, at most [`DropConfig::max_drops`] times; after that it is left out of
//! the scene and listed in the [`DropReport`]. So every object of a settled scene is inside the bin
//! and no deeper than that limit in anything.
//!
//! Determinism: rapier runs single-threaded (no `parallel` feature), with a fixed `dt`, and bodies
//! are inserted in a fixed order, so the same inputs and random stream give bit-identical poses.
//! `length_unit` is set to 0.1 m, the size of our objects, which scales rapier's allowed contact
//! error (0.5 mm), prediction distance (2 mm) and sleep thresholds to them.
//!
//! [`max_penetration_m`] and [`inside_bin`] check the result on the true (rendered) geometry.
//!
//! One concept a file:
//!
//! - `config`: the simulation's settings, [`DropConfig`], and what a drop did, [`DropReport`];
//!   the classes' densities;
//! - `colliders`: what the simulation collides (the bin grown thick, objects as compounds with
//!   prisms for cylinders);
//! - `containment`: whether an object lies inside the bin, [`inside_bin`] (to
//!   [`INSIDE_TOLERANCE_M`]);
//! - `penetration`: penetration depths on the true geometry, [`penetrations`] ([`Penetration`])
//!   and [`max_penetration_m`];
//! - `drop`: the drop itself, releases, re-drops and the rest test, [`settle`].

mod colliders;
mod config;
mod containment;
mod drop;
mod penetration;

/// Hand-built bins, objects and scenes for the physics tests.
#[cfg(test)]
mod test_scenes;

pub use config::{DropConfig, DropReport};
pub use containment::{INSIDE_TOLERANCE_M, inside_bin};
pub use drop::settle;
pub use penetration::{Penetration, max_penetration_m, penetrations};
