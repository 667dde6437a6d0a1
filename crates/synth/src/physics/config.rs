//! Settings of the drop simulation ([`DropConfig`]), what one drop did ([`DropReport`]), and the
//! density of each class.

use crate::error::SynthError;
use crate::scene::ObjectClass;

/// Settings of the drop simulation. Defaults are documented per field.
#[derive(Clone, Debug, PartialEq)]
pub struct DropConfig {
    /// Time step, seconds. Default 1/60 s, rapier's own; CCD keeps fast bodies out of thin walls.
    pub dt: f32,
    /// Step cap for the whole drop. Default 1800 (30 s simulated): 50 objects typically need 4-10 s;
    /// at the cap, objects still queued, outside the bin or pressed in too deep are left out, the
    /// rest keep their poses.
    pub max_steps: usize,
    /// A body is at rest below this speed, m/s. Default 0.01.
    pub rest_linear_mps: f32,
    /// A body is at rest below this angular speed, rad/s. Default 0.1.
    pub rest_angular_rps: f32,
    /// The scene has settled once every body has been at rest this many steps in a row. Default 10.
    pub rest_steps: usize,
    /// Releases are tried every this many steps. Default 2.
    pub release_interval_steps: usize,
    /// How often one object may be dropped (the first drop included) before it is left out.
    /// Default 4.
    pub max_drops: u32,
    /// Objects' friction coefficient. Default 0.5 (plastic, cardboard, painted metal on each other).
    pub friction: f32,
    /// Bin friction coefficient. Default 0.6.
    pub bin_friction: f32,
    /// Restitution of objects and bin. Default 0.1: hollow objects barely bounce.
    pub restitution: f32,
    /// Angular damping, 1/s. Default 0.8: stands in for the rolling resistance rapier does not model,
    /// so cylinders lying on the floor stop rolling within seconds.
    pub angular_damping: f32,
    /// Linear damping, 1/s. Default 0.1 (air drag, roughly).
    pub linear_damping: f32,
    /// Solver iterations per step. Default 8, twice rapier's: with fewer, deep piles press into each
    /// other more (more re-drops); more cost time for little gain.
    pub solver_iterations: usize,
    /// Natural frequency of contacts, Hz, objects with each other and with the bin alike. Default
    /// 60, twice rapier's 30: softer contacts let the pile's weight press objects millimetres into
    /// each other. Rapier's default doubles it for contacts with fixed bodies, but 120 Hz at a
    /// 60 Hz step with 8 iterations keeps a standing bottle rocking on its base for ever.
    pub contact_hz: f32,
    /// Deepest penetration (metres) a settled object may have into a neighbour or the bin, on the
    /// true geometry; a deeper one is dropped again like an object outside the bin. Default 0.003.
    pub max_penetration_m: f32,
    /// Damping ratio of contacts. Default 10, rapier's (overdamped: piles come to rest sooner).
    pub contact_damping_ratio: f32,
}

impl Default for DropConfig {
    fn default() -> Self {
        DropConfig {
            dt: 1.0 / 60.0,
            max_steps: 1800,
            rest_linear_mps: 0.01,
            rest_angular_rps: 0.1,
            rest_steps: 10,
            release_interval_steps: 2,
            max_drops: 4,
            friction: 0.5,
            bin_friction: 0.6,
            restitution: 0.1,
            angular_damping: 0.8,
            linear_damping: 0.1,
            solver_iterations: 8,
            contact_hz: 60.0,
            contact_damping_ratio: 10.0,
            max_penetration_m: 0.003,
        }
    }
}

impl DropConfig {
    /// Checks that every setting is usable (positive step, caps and coefficients in range).
    pub fn validate(&self) -> Result<(), SynthError> {
        let invalid = |problem: String| {
            Err(SynthError::InvalidConfig {
                what: "drop config",
                problem,
            })
        };
        if !(self.dt > 0.0 && self.dt <= 0.1) {
            return invalid(format!("dt {} s; expected (0, 0.1]", self.dt));
        }
        if self.max_steps == 0
            || self.release_interval_steps == 0
            || self.max_drops == 0
            || self.solver_iterations == 0
        {
            return invalid(
                "max_steps, release_interval_steps, max_drops and solver_iterations must be > 0"
                    .into(),
            );
        }
        if !(self.contact_hz.is_finite() && self.contact_hz > 0.0) {
            return invalid(format!("contact_hz {}; expected > 0", self.contact_hz));
        }
        if !(self.contact_damping_ratio.is_finite() && self.contact_damping_ratio > 0.0) {
            return invalid(format!(
                "contact_damping_ratio {}; expected > 0",
                self.contact_damping_ratio
            ));
        }
        let coefficients = [
            self.rest_linear_mps,
            self.rest_angular_rps,
            self.friction,
            self.bin_friction,
            self.restitution,
            self.angular_damping,
            self.linear_damping,
            self.max_penetration_m,
        ];
        if coefficients.iter().any(|c| !(c.is_finite() && *c >= 0.0)) || self.restitution > 1.0 {
            return invalid("thresholds, friction, damping must be >= 0, restitution <= 1".into());
        }
        Ok(())
    }
}

/// What happened during one drop.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct DropReport {
    /// Simulation steps run.
    pub steps: usize,
    /// Re-drops: objects taken out (fallen out, at rest outside the footprint, or pressed in too
    /// deep) and released again.
    pub redrops: usize,
    /// Indices (into the input list) of objects left out after [`DropConfig::max_drops`] drops or
    /// at the step cap; the output list keeps the others in their input order.
    pub left_out: Vec<usize>,
    /// Whether every remaining body was at rest when the simulation stopped (false: the step cap;
    /// the scene is still valid, every object inside and none pressed in too deep). Seen in about
    /// 1 of 30 five-object scenes: a bottle standing on its base keeps rocking a few degrees in
    /// rapier whatever the damping, restitution, friction or contact stiffness.
    pub settled: bool,
}

/// Density of a class, kg/m^3: averaged over the whole hull (bottles and cans part-filled).
pub(super) fn density(class: ObjectClass) -> f32 {
    match class {
        ObjectClass::Bottle => 300.0,
        ObjectClass::Can => 500.0,
        ObjectClass::Box => 200.0,
        ObjectClass::Mesh(class) => class.density,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn drop_config_validation() {
        assert!(DropConfig::default().validate().is_ok());
        let bad = DropConfig {
            dt: 0.0,
            ..Default::default()
        };
        assert!(bad.validate().is_err());
        let bad = DropConfig {
            restitution: 1.5,
            ..Default::default()
        };
        assert!(bad.validate().is_err());
    }
}
