//! Tests of `convert::session`: CreateSession validation and FaRe overrides both ways.

use super::{keyframe, rgb, spec};
use crate::convert::{fare_from_proto, fare_to_proto, session_from_proto};
use crate::domain::{
    CounterPolicy, DisplacementMeasure, GripperMeasure, HypothesisKind, PrefixProgressPolicy,
    ResetProgressPolicy,
};
use crate::v1;

#[test]
fn session_validation() {
    let cams = spec().cameras;
    let mut req = v1::CreateSessionRequest {
        instruction: "  ".into(),
        ..Default::default()
    };
    assert_eq!(
        session_from_proto(&req, &cams).unwrap_err().to_string(),
        "instruction: must not be empty"
    );
    req.instruction = "stack the blocks".into();
    // The wire only decodes: an unknown hypothesis number is named by its index; the
    // set itself and the ranges are FareSettings::validate's (fare-controller).
    req.fare = Some(v1::FareSettings {
        hypotheses: vec![1, 9],
        ..Default::default()
    });
    assert_eq!(
        session_from_proto(&req, &cams).unwrap_err().to_string(),
        "fare.hypotheses[1]: unknown hypothesis 9"
    );
    req.fare = Some(v1::FareSettings {
        hypotheses: vec![v1::Hypothesis::Prefix as i32],
        epsilon_p: Some(-0.1),
        ..Default::default()
    });
    let o = session_from_proto(&req, &cams).unwrap().fare;
    assert_eq!(
        (o.hypotheses, o.epsilon_p),
        (Some(vec![HypothesisKind::Prefix]), Some(-0.1))
    );
    req.fare = None;
    req.goal = Some(v1::Keyframe {
        views: vec![rgb(8, 10, 0), rgb(4, 6, 0)],
        capture_time_s: 0.0,
    });
    assert_eq!(
        session_from_proto(&req, &cams).unwrap_err().to_string(),
        "goal.views[1].width: expected 5, got 6"
    );
    req.goal = Some(keyframe(0.0));
    req.fare = Some(v1::FareSettings {
        hypotheses: vec![1, 3],
        lambda_c: Some(1.0),
        ..Default::default()
    });
    let s = session_from_proto(&req, &cams).unwrap();
    assert_eq!(s.instruction, "stack the blocks");
    assert!(s.goal.is_some());
    assert_eq!(
        s.fare.hypotheses,
        Some(vec![HypothesisKind::Continue, HypothesisKind::Reset])
    );
    assert_eq!(fare_to_proto(&s.fare).hypotheses, vec![1, 3]);
}

#[test]
fn open_choice_overrides_round_trip_and_bad_enums_name_the_field() {
    let wire = v1::FareSettings {
        cooldown_steps: Some(2),
        budget_without_trigger: Some(true),
        counter_policy: v1::CounterPolicy::Keep as i32,
        peak_policy: v1::PeakPolicy::Keep as i32,
        prefix_progress: v1::PrefixProgressPolicy::PrefixProgressRollBackToAnchor as i32,
        reset_progress: v1::ResetProgressPolicy::ResetProgressZero as i32,
        displacement: v1::DisplacementMeasure::PathLength as i32,
        gripper: v1::GripperMeasure::TotalVariation as i32,
        reference_observations: Some(3),
        history_capacity: Some(8),
        view_downscale: Some(2),
        ..Default::default()
    };
    let o = fare_from_proto(&wire, "fare").unwrap();
    assert_eq!(o.counter_policy, Some(CounterPolicy::Keep));
    assert_eq!(
        o.prefix_progress,
        Some(PrefixProgressPolicy::RollBackToAnchor)
    );
    assert_eq!(o.reset_progress, Some(ResetProgressPolicy::Zero));
    assert_eq!(o.displacement, Some(DisplacementMeasure::PathLength));
    assert_eq!(o.gripper, Some(GripperMeasure::TotalVariation));
    assert_eq!(o.view_downscale, Some(2));
    assert_eq!(fare_to_proto(&o), wire);
    // UNSPECIFIED keeps the server's setting.
    let o = fare_from_proto(&v1::FareSettings::default(), "fare").unwrap();
    assert_eq!((o.counter_policy, o.gripper), (None, None));
    let bad = v1::FareSettings {
        peak_policy: 9,
        ..Default::default()
    };
    assert_eq!(
        fare_from_proto(&bad, "fare").unwrap_err().to_string(),
        "fare.peak_policy: unknown enum value 9"
    );
}
