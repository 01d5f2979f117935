//! The paper's rule for describing a move between neighbouring viewpoints.
//!
//! FlexVLN writes every follower action as `{directional phrase} to {object}, facing toward
//! {scene}`. The directional phrase depends on the turn and the height change:
//!
//! | condition                                  | phrase          |
//! |--------------------------------------------|-----------------|
//! | height change > +0.2 m                     | go upstairs     |
//! | height change < −0.2 m                     | go downstairs   |
//! | \|turn\| < 30°                             | go forward      |
//! | 30° ≤ \|turn\| ≤ 150°, clockwise / counter | turn right/left |
//! | otherwise                                  | turn around     |
//!
//! The height rule wins over the turn rule: on a staircase the height change is what a
//! follower model recognises.

use std::fmt;

/// Height change (metres) above which a move is "upstairs"/"downstairs".
pub const STAIRS_THRESHOLD_M: f64 = 0.2;
/// Turns (degrees) below this are "go forward".
pub const FORWARD_MAX_DEG: f64 = 30.0;
/// Turns (degrees) up to this are "turn left/right"; above it "turn around".
pub const TURN_MAX_DEG: f64 = 150.0;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum MoveDirection {
    GoForward,
    TurnLeft,
    TurnRight,
    TurnAround,
    GoUpstairs,
    GoDownstairs,
}

impl MoveDirection {
    pub fn phrase(self) -> &'static str {
        match self {
            MoveDirection::GoForward => "go forward",
            MoveDirection::TurnLeft => "turn left",
            MoveDirection::TurnRight => "turn right",
            MoveDirection::TurnAround => "turn around",
            MoveDirection::GoUpstairs => "go upstairs",
            MoveDirection::GoDownstairs => "go downstairs",
        }
    }

    /// The follower's action text: `{phrase} to {object}, facing toward {scene}`.
    pub fn action_text(self, object: &str, scene: &str) -> String {
        format!("{} to {object}, facing toward {scene}", self.phrase())
    }
}

impl fmt::Display for MoveDirection {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.phrase())
    }
}

/// Describe a move with relative turn `turn_rad` (positive = clockwise/right, any range)
/// and height change `dz_m` (target minus current, metres).
pub fn describe_move(turn_rad: f64, dz_m: f64) -> MoveDirection {
    if dz_m > STAIRS_THRESHOLD_M {
        return MoveDirection::GoUpstairs;
    }
    if dz_m < -STAIRS_THRESHOLD_M {
        return MoveDirection::GoDownstairs;
    }
    // Compare in radians so that a turn given as `30f64.to_radians()` sits exactly on the
    // boundary (a round trip through degrees would land a hair below it).
    let turn = super::geometry::wrap_pi(turn_rad);
    let mag = turn.abs();
    if mag < FORWARD_MAX_DEG.to_radians() {
        MoveDirection::GoForward
    } else if mag <= TURN_MAX_DEG.to_radians() {
        if turn > 0.0 {
            MoveDirection::TurnRight
        } else {
            MoveDirection::TurnLeft
        }
    } else {
        MoveDirection::TurnAround
    }
}
