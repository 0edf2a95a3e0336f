//! The world's unit tests: determinism, command limits, grasping and the measured
//! fingers, the ground truth along a pick-and-place, injected failures, and the helpers.

use super::*;
use crate::failure::{EventKind, FailureConfig, FailureKind};

#[test]
fn deterministic_from_the_seed() {
    let (a, b, c) = (Sim::robotwin(7), Sim::robotwin(7), Sim::robotwin(8));
    assert_eq!(a, b);
    assert_ne!(a.block, c.block);
    assert!(a.start_distance >= MIN_START_DISTANCE_M);
}

#[test]
fn commands_are_rate_limited_and_clamped() {
    let mut s = Sim::robotwin(2);
    let mut a = vec![f32::NAN; 16];
    a[0] = 100.0;
    a[2] = -100.0;
    a[7] = 7.0;
    let start = s.arms[0].pos;
    let exec = s.step(&a);
    let moved = (0..3)
        .map(|k| (s.arms[0].pos[k] - start[k]).powi(2))
        .sum::<f32>()
        .sqrt();
    assert!(moved <= MAX_STEP_M + 1e-6);
    assert_eq!(s.arms[0].gripper, 1.0);
    // NaN channels keep their previous values; the right arm did not move.
    assert_eq!(s.arms[1], home(1, 2));
    assert_eq!(exec, s.pose_action());
    for _ in 0..200 {
        s.step(&a);
    }
    assert_eq!(s.arms[0].pos[0], WORKSPACE.x.1);
    assert_eq!(s.arms[0].pos[2], WORKSPACE.z.0);
    assert!(exec.iter().all(|v| v.is_finite()));
    // A zero quaternion is ignored.
    let mut z = s.pose_action();
    z[3..7].copy_from_slice(&[0.0; 4]);
    s.step(&z);
    assert_eq!(s.arms[0].quat, [1.0, 0.0, 0.0, 0.0]);
}

/// Moves arm 0 to (x, y, z) with gripper g in 100 steps.
fn goto(s: &mut Sim, x: f32, y: f32, z: f32, g: f32) {
    let mut a = s.pose_action();
    a[0..3].copy_from_slice(&[x, y, z]);
    a[7] = g;
    for _ in 0..100 {
        s.step(&a);
    }
}

#[test]
fn a_held_block_stops_the_measured_fingers() {
    let mut s = Sim::robotwin(3);
    let b = s.block.pos;
    goto(&mut s, b[0], b[1], BLOCK_REST_Z, 1.0);
    // Free fingers read what they were commanded.
    assert_eq!(s.measured_state(), s.pose_action());
    goto(&mut s, b[0], b[1], 0.15, 1.0);
    goto(&mut s, b[0], b[1], 0.15, 0.2);
    assert_eq!(s.held_by, None, "closed in the air");
    assert_eq!(s.measured_state()[7], 0.2);
    goto(&mut s, b[0], b[1], 0.15, 1.0);
    goto(&mut s, b[0], b[1], BLOCK_REST_Z, 1.0);
    // Closing on the block: the command goes to 0, the fingers stop on the block, and
    // a command jittering below the block's width reads steady.
    for g in [0.0, 0.3, 0.1, 0.25] {
        let mut a = s.pose_action();
        a[7] = g;
        s.step(&a);
        assert_eq!(s.held_by, Some(0));
        let m = s.measured_state();
        assert_eq!(m[7], HELD_OPENING, "command {g}");
        assert_eq!(m[..7], s.pose_action()[..7]);
        assert_eq!(m[8..], s.pose_action()[8..]);
    }
    const { assert!(HELD_OPENING < GRIPPER_CLOSED_BELOW) };
}

#[test]
fn grasp_carry_place_and_progress() {
    let mut s = Sim::robotwin(3);
    let phi0 = s.phi();
    assert!(phi0 < 0.25, "{phi0}");
    assert_eq!(s.phase(), Phase::Reach);
    let (b, t) = (s.block.pos, s.target);
    goto(&mut s, b[0], b[1], 0.1, 1.0);
    assert!(s.phi() > phi0);
    goto(&mut s, b[0], b[1], BLOCK_REST_Z, 1.0);
    assert_eq!(s.phase(), Phase::Grasp);
    assert_eq!(s.held_by, None);
    goto(&mut s, b[0], b[1], BLOCK_REST_Z, 0.0);
    assert_eq!(s.held_by, Some(0));
    assert_eq!(s.phase(), Phase::Lift);
    let held = s.phi();
    assert!(held >= 0.35, "{held}");
    goto(&mut s, b[0], b[1], 0.12, 0.0);
    assert_eq!(s.phase(), Phase::Carry);
    let lifted = s.phi();
    assert!(lifted > held, "{lifted} > {held}");
    goto(&mut s, t[0], t[1], 0.12, 0.0);
    assert_eq!(s.phase(), Phase::Place);
    let over = s.phi();
    assert!(over > lifted);
    goto(&mut s, t[0], t[1], 0.03, 0.0);
    assert!(s.phi() > over);
    assert!(!s.succeeded(), "still held");
    let mut p_acc = integrate(0.0, hop(0.0, s.phi()));
    let before = s.phi();
    goto(&mut s, t[0], t[1], 0.03, 1.0);
    assert_eq!(s.held_by, None);
    assert_eq!(s.phase(), Phase::Done);
    assert_eq!(s.phi(), 1.0);
    assert!(s.succeeded());
    p_acc = integrate(p_acc, hop(before, s.phi()));
    assert!((p_acc - 1.0).abs() < 1e-5);
    let kinds: Vec<_> = s.log().iter().map(|e| &e.kind).collect();
    assert_eq!(kinds.len(), 3, "{kinds:?}");
    assert!(
        matches!(kinds[0], &EventKind::Grasp { arm: 0, distance } if distance < GRASP_RADIUS_M),
        "{kinds:?}"
    );
    assert_eq!(
        kinds[1..],
        [&EventKind::Release { arm: 0 }, &EventKind::Success]
    );
    // Success is latched: picking the block up again does not undo it.
    goto(&mut s, t[0], t[1], BLOCK_REST_Z, 0.0);
    goto(&mut s, t[0], t[1], 0.12, 0.0);
    assert!(!s.on_target());
    assert!(s.succeeded());
}

#[test]
fn a_closed_gripper_catches_nothing_and_a_dropped_block_falls() {
    let mut s = Sim::robotwin(4);
    let b = s.block.pos;
    goto(&mut s, b[0], b[1], 0.1, 0.0);
    goto(&mut s, b[0], b[1], BLOCK_REST_Z, 0.0);
    assert_eq!(s.held_by, None, "closed before arriving");
    goto(&mut s, b[0], b[1], BLOCK_REST_Z, 1.0);
    goto(&mut s, b[0], b[1], BLOCK_REST_Z, 0.0);
    assert_eq!(s.held_by, Some(0));
    goto(&mut s, b[0], b[1], 0.2, 0.0);
    let mut a = s.pose_action();
    a[7] = 1.0;
    s.step(&a);
    assert_eq!(s.held_by, None);
    assert!(s.block.pos[2] > BLOCK_REST_Z);
    assert!(!s.block_resting());
    for _ in 0..10 {
        s.step(&a);
    }
    assert!(s.block_resting());
    // Dropped off the pad: no success, Φ back in the reach stage.
    assert!(!s.succeeded());
    assert!(s.phi() <= 0.25);
}

#[test]
fn injected_failures_are_logged_with_their_step() {
    let run = |kind: FailureKind| {
        let mut s = Sim::robotwin(6).with_failures(FailureConfig::only(kind));
        let (b, t) = (s.block.pos, s.target);
        goto(&mut s, b[0], b[1], BLOCK_REST_Z, 1.0);
        goto(&mut s, b[0], b[1], BLOCK_REST_Z, 0.0);
        goto(&mut s, b[0], b[1], 0.12, 0.0);
        goto(&mut s, t[0], t[1], 0.12, 0.0);
        goto(&mut s, t[0], t[1], 0.03, 0.0);
        goto(&mut s, t[0], t[1], 0.03, 1.0);
        s
    };
    let miss = run(FailureKind::GraspMiss);
    let e = &miss.log()[0];
    assert!(matches!(e.kind, EventKind::GraspMiss { arm: 0, .. }));
    // Closing started at step 100 and crossed 0.5 on the first step (a step command).
    assert_eq!(e.step, 100);
    assert_eq!(miss.held_by, None);
    assert!(!miss.succeeded());

    let slip = run(FailureKind::Slip);
    assert!(slip
        .log()
        .iter()
        .any(|e| matches!(e.kind, EventKind::Slip { arm: 0 })));
    assert!(!slip.succeeded());

    let nudge = run(FailureKind::ReleaseNudge);
    let last: Vec<_> = nudge.log().iter().map(|e| (e.step, &e.kind)).collect();
    assert!(matches!(last[1].1, EventKind::Release { arm: 0 }));
    assert!(matches!(last[2].1, EventKind::ReleaseNudge { arm: 0, .. }));
    assert_eq!(last[1].0, last[2].0);
    assert!(!nudge.succeeded());
    assert!(nudge.block_to_target() > TARGET_RADIUS_M);
}

#[test]
fn hops_integrate_back_to_phi() {
    let phis = [0.0f32, 0.2, 0.5, 0.4, 0.4, 0.9, 0.1, 1.0, 0.0, 0.3];
    let mut p_acc = 0.0;
    for w in phis.windows(2) {
        p_acc = integrate(p_acc, hop(w[0], w[1]));
        assert!((p_acc - w[1]).abs() < 1e-5, "{w:?}: {p_acc}");
    }
}

#[test]
fn one_arm_layouts_work_too() {
    let layout = vec![ArmChannels {
        name: "left".into(),
        position: [0, 1, 2],
        quaternion: [4, 5, 6, 7],
        gripper: 3,
    }];
    let mut s = Sim::new(5, layout, 8);
    assert_eq!(s.step(&[0.0; 8]).len(), 8);
    // Short commands are fine.
    assert_eq!(s.step(&[0.1]).len(), 8);
}

#[test]
fn the_goal_has_the_block_on_the_target() {
    let s = Sim::robotwin(4);
    let g = s.goal();
    assert_eq!(g.phi(), 1.0);
    assert_eq!(g.phase(), Phase::Done);
}

#[test]
fn yaw_quaternions_round_trip() {
    for yaw in [-0.7f32, 0.0, 0.3, 1.2] {
        assert!((quat_yaw(yaw_quat(yaw)) - yaw).abs() < 1e-5);
    }
}
