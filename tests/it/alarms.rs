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
    assert_eq!((c.id, c.state), ("thick_gauge", None));
    assert!(a.list().is_empty());
    assert_eq!(a.shelved()[0].reason, "gauge 1 calibration");
    assert_eq!(a.shelved()[0].until_ms, 1_000 + 30 * 60_000);
    assert!(a.set("thick_gauge", true, msg, 2_000).is_none());
    assert!(a.ack("thick_gauge", 2_000).is_err());
    // Other alarms are not affected.
    assert!(a.set("drive_fault", true, || "trip".into(), 2_000).is_some());
    // Not yet; then the time is up and a condition still present raises it again, unacked.
    assert!(a.expire(1_000 + 30 * 60_000 - 1).is_empty());
    assert_eq!(a.expire(1_000 + 30 * 60_000).len(), 1);
    assert_eq!(a.set("thick_gauge", true, msg, 1_801_000).unwrap().state, Some(AlarmState::ActiveUnacked));
    // Shelving a normal alarm ahead (no change to announce); unshelving at once.
    assert!(a.shelve("thin_gauge", "otto", "gauge 2 head service", 480.0, 0).unwrap().is_none());
    assert_eq!(a.unshelve("thin_gauge").unwrap().by, "otto");
    assert_eq!(a.unshelve("thin_gauge"), Err(ShelveError::NotShelved("thin_gauge".into())));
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
    // A saved shelf of an unknown alarm is not restored.
    let mut saved = a.shelved().to_vec();
    a.shelve("drive_fault", "otto", "drive maintenance", 60.0, 0).unwrap();
    saved.push(a.shelved()[0].clone());
    saved.push(filmline::runtime::alarms::Shelved { id: "warp_core".into(), ..saved[0].clone() });
    let mut b = Alarms::default();
    b.restore_shelved(&saved);
    assert_eq!(b.shelved().len(), 1);
}
