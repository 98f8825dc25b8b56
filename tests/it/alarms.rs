//! The ISA-18.2 alarm states and the debounced thresholds.

use filmline::runtime::alarms::{AckError, AlarmState, Alarms, Debounce, ShelveError};

#[test]
fn raise_ack_clear_and_return_to_normal_unacked() {
    let mut a = Alarms::default();
    let msg = || "thin film off".to_string();
    // Raised: active-unacked.
    let c = a.set("thin_deviation", true, msg, 1).unwrap();
    assert_eq!(c.state, Some(AlarmState::ActiveUnacked));
    assert!(a.set("thin_deviation", true, msg, 2).is_none(), "no change while it stays active");
    // Ack: active-acked; clearing then removes it.
    assert_eq!(a.ack("thin_deviation", 3).unwrap().state, Some(AlarmState::ActiveAcked));
    assert_eq!(a.ack("thin_deviation", 3), Err(AckError::NothingToAck("thin_deviation".into())));
    assert_eq!(a.set("thin_deviation", false, msg, 4).unwrap().state, None);
    assert!(a.list().is_empty());
    // Cleared before the ack: cleared-unacked until acknowledged, re-raised if it comes back.
    a.set("drive_fault", true, || "trip".into(), 5);
    assert_eq!(a.set("drive_fault", false, || "trip".into(), 6).unwrap().state, Some(AlarmState::ClearedUnacked));
    assert_eq!(a.list()[0].state, AlarmState::ClearedUnacked);
    assert_eq!(a.set("drive_fault", true, || "trip again".into(), 7).unwrap().state, Some(AlarmState::ActiveUnacked));
    assert_eq!(a.list()[0].message, "trip again");
    a.set("drive_fault", false, String::new, 8);
    assert_eq!(a.ack("drive_fault", 9).unwrap().state, None);
    assert!(a.list().is_empty());
    assert_eq!(a.ack("warp_core", 9), Err(AckError::Unknown("warp_core".into())));
}

#[test]
fn debounce_needs_the_delay_and_clears_inside_the_deadband() {
    let mut d = Debounce::new(1.0, 0.2, 3);
    assert!(!d.update(Some(1.5)));
    assert!(!d.update(Some(1.5)));
    assert!(!d.update(Some(0.5)), "a sample back inside restarts the count");
    for _ in 0..2 {
        assert!(!d.update(Some(-1.2)));
    }
    assert!(d.update(Some(-1.2)));
    // 0.9 is inside the limit but not inside limit − deadband: stays active.
    for _ in 0..5 {
        assert!(d.update(Some(0.9)));
    }
    assert!(d.update(None), "no measurement holds the state");
    assert!(d.update(Some(0.7)));
    assert!(d.update(Some(0.7)));
    assert!(!d.update(Some(0.7)));
}

#[test]
fn a_saved_table_is_restored_without_unknown_or_repeated_ids() {
    use filmline::runtime::alarms::{AlarmState, Alarms, SavedAlarm};
    let mut a = Alarms::default();
    a.set("thin_gauge", true, || "gauge 2 off sheet".into(), 1_000);
    a.set("thin_gauge", false, String::new, 2_000);
    a.set("drive_fault", true, || "drive".into(), 3_000);
    let mut saved = a.saved();
    saved.push(SavedAlarm {
        id: "retired_alarm".into(),
        state: AlarmState::ActiveUnacked,
        message: "from another version".into(),
        raised_ms: 0,
        changed_ms: 0,
    });
    saved.push(saved[0].clone());
    let mut b = Alarms::default();
    assert_eq!(b.restore(&saved), vec!["retired_alarm".to_string()]);
    assert_eq!(b.list(), a.list());
    // Restored active, its condition gone at the first evaluation: cleared, still to be acked.
    let change = b.set("drive_fault", false, String::new, 4_000).expect("a state change");
    assert_eq!(change.state, Some(AlarmState::ClearedUnacked));
}

#[test]
fn a_shelved_alarm_raises_nothing_until_its_time_is_up() {
    let mut a = Alarms::default();
    let msg = || "gauge 1 scans not usable".to_string();
    a.set("thick_gauge", true, msg, 0);
    // Shelved: out of the list, nothing to acknowledge, the condition raises nothing.
    let c = a.shelve("thick_gauge", "otto", "  gauge 1 calibration  ", 30.0, 1_000).unwrap().unwrap();
    assert_eq!((c.id, c.state, c.shelved), ("thick_gauge", None, true));
    assert!(a.list().is_empty());
    assert_eq!(a.shelved()[0].reason, "gauge 1 calibration");
    assert_eq!(a.shelved()[0].until_ms, 1_000 + 30 * 60_000);
    assert!(a.set("thick_gauge", true, msg, 2_000).is_none());
    assert_eq!(a.ack("thick_gauge", 2_000), Err(AckError::Shelved("thick_gauge".into())));
    // Other alarms are not affected.
    assert!(a.set("drive_fault", true, || "trip".into(), 2_000).is_some());
    // Not yet; then the time is up and a condition still present raises it again, unacked.
    assert!(a.expire(1_000 + 30 * 60_000 - 1).is_empty());
    let done = a.expire(1_000 + 30 * 60_000);
    assert_eq!(done.len(), 1);
    // Still present: back at once, unacknowledged, with the latest text.
    let back = done[0].1.as_ref().expect("raised again");
    assert_eq!((back.id, back.state), ("thick_gauge", Some(AlarmState::ActiveUnacked)));
    assert_eq!(a.list().iter().find(|x| x.id == "thick_gauge").unwrap().state, AlarmState::ActiveUnacked);
    // A condition reported only when it changes (a model rejection) is not lost by a shelf:
    // shelved while active, nothing reported meanwhile, unshelved: back.
    a.set("inner_model", true, || "estimate rejected".into(), 0);
    a.shelve("inner_model", "erin", "re-identifying", 10.0, 0).unwrap();
    let (_, back) = a.unshelve("inner_model", 5).unwrap();
    assert_eq!(back.unwrap().state, Some(AlarmState::ActiveUnacked));
    // Cleared while shelved: not back.
    a.ack("inner_model", 6).unwrap();
    a.shelve("inner_model", "erin", "re-identifying", 10.0, 7).unwrap();
    assert!(a.set("inner_model", false, String::new, 8).is_none());
    assert!(a.unshelve("inner_model", 9).unwrap().1.is_none());
    assert!(!a.list().iter().any(|x| x.id == "inner_model"));
    // A cleared alarm waits for its acknowledgement, not for a shelf.
    a.set("outer_model", true, || "rejected".into(), 0);
    a.set("outer_model", false, String::new, 1);
    assert_eq!(a.shelve("outer_model", "erin", "x", 10.0, 2), Err(ShelveError::Cleared("outer_model".into())));
    // Shelving a normal alarm ahead (no change to announce); unshelving at once.
    assert!(a.shelve("thin_gauge", "otto", "gauge 2 head service", 480.0, 0).unwrap().is_none());
    assert_eq!(a.unshelve("thin_gauge", 1).unwrap().0.by, "otto");
    assert_eq!(a.unshelve("thin_gauge", 1), Err(ShelveError::NotShelved("thin_gauge".into())));
    // Refused, naming the field; nothing changes.
    let before = a.shelved().to_vec();
    for (minutes, reason, field) in
        [(0.0, "x", "minutes"), (481.0, "x", "minutes"), (f64::NAN, "x", "minutes"), (10.0, "  ", "reason")]
    {
        match a.shelve("drive_fault", "otto", reason, minutes, 0) {
            Err(ShelveError::Invalid { field: f, .. }) => assert_eq!(f, field),
            other => panic!("{minutes} {reason:?}: {other:?}"),
        }
    }
    assert_eq!(a.shelve("warp_core", "otto", "x", 10.0, 0), Err(ShelveError::Unknown("warp_core".into())));
    assert_eq!(a.shelved(), &before[..]);
    assert!(a.list().iter().any(|x| x.id == "drive_fault"));
    // Restored: unknown ids and repeats dropped, bounded to a shift, taken off the list.
    a.shelve("drive_fault", "otto", "drive maintenance", 60.0, 0).unwrap();
    let mut saved = a.shelved().to_vec();
    let shelf = saved.iter().find(|s| s.id == "drive_fault").unwrap().clone();
    saved.push(filmline::runtime::alarms::Shelved { until_ms: 1, ..shelf.clone() });
    saved.push(filmline::runtime::alarms::Shelved { id: "warp_core".into(), ..shelf.clone() });
    saved.push(filmline::runtime::alarms::Shelved { id: "history".into(), until_ms: i64::MAX, ..shelf });
    let mut b = Alarms::default();
    b.set("history", true, || "database down".into(), 0);
    b.restore_shelved(&saved);
    let ids: Vec<&str> = b.shelved().iter().map(|s| s.id.as_str()).collect();
    assert_eq!(ids, ["drive_fault", "history"]);
    assert_eq!(b.shelved()[0].until_ms, 60 * 60_000, "the first copy");
    assert_eq!(b.shelved()[1].until_ms, 480 * 60_000, "at most a shift");
    assert!(b.list().is_empty(), "a shelved id is not listed");
}

/// A deviation alarm shelved while the gauge's scans are not usable returns with a text that
/// says so, not a value of NaN; with a value it shows it and the setpoint.
#[test]
fn a_deviation_alarm_without_a_usable_scan_says_so_instead_of_nan() {
    use filmline::runtime::alarms::deviation_text;
    assert_eq!(
        deviation_text("thin film", Some(86.2345), 85.0, 2, "1 %"),
        "thin film 86.23 µm off setpoint 85.00 µm by more than 1 %"
    );
    let mut a = Alarms::default();
    a.set("thin_deviation", true, || deviation_text("thin film", Some(86.5), 85.0, 2, "1 %"), 0);
    a.shelve("thin_deviation", "otto", "gauge 2 service", 10.0, 1).unwrap();
    // Gauge 2 off the sheet: the condition holds (debounced), no value.
    assert!(a.set("thin_deviation", true, || deviation_text("thin film", None, 85.0, 2, "1 %"), 2).is_none());
    let (_, back) = a.unshelve("thin_deviation", 3).unwrap();
    let back = back.expect("still present: back");
    assert!(!back.message.contains("NaN"), "{}", back.message);
    assert_eq!(back.message, "thin film off setpoint 85.00 µm by more than 1 % (no usable scan now)");
}

/// A gauge's alarm: two rejected scans in a row raise it, two usable in a row clear it; one of
/// either between the other kind changes nothing (no raise and clear every 45 s).
#[test]
fn a_gauge_alarm_needs_two_scans_in_a_row_to_raise_and_to_clear() {
    use filmline::runtime::alarms::ScanRun;
    let mut g = ScanRun::default();
    let seen: Vec<bool> = [true, false, true, true, false, true, true, false, true, false, false, true]
        .iter()
        .map(|&rejected| g.judge(rejected))
        .collect();
    assert_eq!(seen, [false, false, false, true, true, true, true, true, true, true, false, false]);
    // Restored on after a restart: the first usable scan does not clear it.
    let mut g = ScanRun::seeded(true);
    assert!(g.judge(false));
    assert!(!g.judge(false));
}

/// A shelved alarm whose condition changes marks the saved state out of date (a restart would
/// otherwise not raise it at the shelf's end); its message alone does not.
#[test]
fn a_shelved_condition_that_changes_is_saved() {
    let mut a = Alarms::default();
    a.set("inner_model", true, || "estimate rejected".into(), 0);
    a.shelve("inner_model", "erin", "re-identifying", 10.0, 0).unwrap();
    assert!(!a.take_shelf_changed());
    a.set("inner_model", true, || "another rejection".into(), 1);
    assert!(!a.take_shelf_changed(), "the message alone");
    a.set("inner_model", false, String::new, 2);
    assert!(a.take_shelf_changed());
    assert!(!a.take_shelf_changed(), "taken once");
    a.set("inner_model", true, || "rejected again".into(), 3);
    assert!(a.take_shelf_changed());
}
