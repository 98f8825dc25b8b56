//! The historian on its own: a week of samples through the writer, trend queries that stay
//! within max_points without losing a spike, events and state round trips.

use filmline::history::queries::{self, Source};
use filmline::history::writer::{WriterConfig, run};
use filmline::history::{Db, EventRecord, Record};
use tokio::sync::{mpsc, watch};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_week_of_samples_downsamples_to_max_points_and_keeps_the_spike() {
    let dir = crate::api::temp_dir("hist");
    let db = Db::open(&dir.join("h.db")).await.unwrap();
    let (tx, rx) = mpsc::channel(1024);
    let (stop_tx, stop_rx) = watch::channel(false);
    let writer = tokio::spawn(run(db.clone(), WriterConfig::default(), rx, stop_rx));
    let t0: i64 = 1_800_000_000_000;
    let n = 7 * 24 * 240; // one sample per 15 s for a week
    let spike_at = n / 3;
    for k in 0..n {
        let v = if k == spike_at { 95.0 } else { 85.0 + 0.1 * ((k as f64) * 0.01).sin() };
        tx.send(Record::Samples { t_ms: t0 + k as i64 * 15_000, values: vec![("outer.pv", v), ("inner.out", 30.0)] })
            .await
            .unwrap();
    }
    tx.send(Record::Event(EventRecord::system(t0 + 5, "system", "hello"))).await.unwrap();
    tx.send(Record::State { t_ms: t0, json: "{\"a\":1}".into() }).await.unwrap();
    tx.send(Record::State { t_ms: t0 + 1, json: "{\"a\":2}".into() }).await.unwrap();
    drop(tx);
    let _ = stop_tx.send(true);
    writer.await.unwrap();
    assert_eq!(queries::sample_count(&db, Some("outer.pv")).await.unwrap(), n as i64);
    let to = t0 + n as i64 * 15_000;
    let (source, pts) = queries::trend(&db, "outer.pv", t0, to, 500, 15_000).await.unwrap();
    assert_eq!(source, Source::Rollup1h);
    // Buckets of whole hour rows (20.2 min asked for): each point is its hour's, stamped with it.
    assert_eq!(pts.len(), 168);
    assert!(pts.iter().enumerate().all(|(k, p)| p.t_ms == t0 + k as i64 * 3_600_000), "{:?}", &pts[..3]);
    let top = pts.iter().map(|p| p.max).fold(f64::MIN, f64::max);
    assert_eq!(top, 95.0, "the spike survives downsampling as a bucket max");
    let mean = pts.iter().map(|p| p.mean).sum::<f64>() / pts.len() as f64;
    assert!((mean - 85.0).abs() < 0.05, "{mean}");
    // An hour: raw samples, one point each.
    let (source, pts) = queries::trend(&db, "outer.pv", t0, t0 + 3_600_000, 500, 15_000).await.unwrap();
    assert_eq!(source, Source::Raw);
    assert_eq!(pts.len(), 240);
    // A day at 100 points: 1-minute rollups.
    let (source, pts) = queries::trend(&db, "outer.pv", t0, t0 + 86_400_000, 100, 15_000).await.unwrap();
    assert_eq!(source, Source::Rollup1m);
    assert!(pts.len() <= 100);
    assert!(queries::trend(&db, "outer.pv", t0, t0, 10, 15_000).await.is_err());
    let filter = queries::EventFilter {
        since_ms: t0,
        until_ms: i64::MAX,
        kinds: &["system"],
        limit: 10,
        newest_first: true,
        after: None,
        after_id: None,
        rejected: None,
    };
    let ev = queries::events(&db, filter).await.unwrap();
    assert_eq!(ev.len(), 1);
    assert_eq!(ev[0].message, "hello");
    assert_eq!(queries::load_state(&db).await.unwrap().unwrap().1, "{\"a\":2}");
    assert_eq!(db.health.dropped.load(std::sync::atomic::Ordering::Relaxed), 0);
    db.close().await;
}

/// Three days of samples (one per 15 s) of `outer.pv` through a writer with `cfg`; `value(k)` of
/// sample `k`.
async fn three_days(name: &str, cfg: WriterConfig, value: impl Fn(i64) -> f64) -> (Db, i64) {
    let dir = crate::api::temp_dir(name);
    let db = Db::open(&dir.join("h.db")).await.unwrap();
    let (tx, rx) = mpsc::channel(1024);
    let (stop_tx, stop_rx) = watch::channel(false);
    let writer = tokio::spawn(run(db.clone(), cfg, rx, stop_rx));
    let t0: i64 = 1_800_000_000_000;
    for k in 0..3 * 24 * 240 {
        tx.send(Record::Samples { t_ms: t0 + k * 15_000, values: vec![("outer.pv", value(k))] }).await.unwrap();
    }
    drop(tx);
    let _ = stop_tx.send(true);
    writer.await.unwrap();
    (db, t0)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rollup_trends_count_exactly_the_samples_of_the_range() {
    // 85 µm throughout but for spikes at 10:20 (90), 10:40 (95) and, past the range, 59:50 (99).
    let at = |h: i64, m: i64| (h * 3_600_000 + m * 60_000) / 15_000;
    let (db, t0) = three_days("hist-edges", WriterConfig::default(), |k| {
        if k == at(10, 20) {
            90.0
        } else if k == at(10, 40) {
            95.0
        } else if k == at(59, 50) {
            99.0
        } else {
            85.0
        }
    })
    .await;
    let t = |h: i64, m: i64| t0 + h * 3_600_000 + m * 60_000;
    // 10:30 … 59:30 in 50 points: the 1-h rollups, their first and last hour only half in range.
    let (source, pts) = queries::trend(&db, "outer.pv", t(10, 30), t(59, 30), 50, 15_000).await.unwrap();
    assert_eq!(source, Source::Rollup1h);
    assert_eq!(pts[0].t_ms, t(10, 30));
    assert_eq!(pts[0].max, 95.0, "the spike at 10:40 is in the first point");
    let top = pts.iter().map(|p| p.max).fold(f64::MIN, f64::max);
    assert_eq!(top, 95.0, "nothing from before 10:30 (90 at 10:20) nor after 59:30 (99 at 59:50): {pts:?}");
    assert!(pts.iter().all(|p| p.min == 85.0 && p.t_ms < t(59, 30)), "{pts:?}");
    // Buckets are whole hours on the rollup grid (59.4 min asked for, from 10:00): the first
    // holds the raw samples from 10:30 to 11:00 (120, one of them 95), each other one hour row
    // stamped with its own time, the last the raw samples from 59:00 to 59:30.
    assert_eq!(pts.len(), 50);
    let want = (85.0 * 119.0 + 95.0) / 120.0;
    assert!((pts[0].mean - want).abs() < 1e-9, "{} vs {want}", pts[0].mean);
    assert!(pts[1..].iter().enumerate().all(|(k, p)| p.t_ms == t(11 + k as i64, 0)), "{pts:?}");
    // Within one hour row, on the 1-min rollups and raw samples.
    let (source, pts) = queries::trend(&db, "outer.pv", t(10, 30), t(10, 50), 1, 15_000).await.unwrap();
    assert_eq!((source, pts.len(), pts[0].max), (Source::Rollup1m, 1, 95.0));
    db.close().await;
}

/// A second sample for a `(tag, t_ms)` stored already (two servers on one file, say) is not
/// written and is counted as dropped: the raw table and its rollups agree.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_sample_stored_twice_is_counted_once_in_the_rollups_and_its_loss_counted() {
    let dir = crate::api::temp_dir("hist-dup");
    let db = Db::open(&dir.join("h.db")).await.unwrap();
    let (tx, rx) = mpsc::channel(1024);
    let (stop_tx, stop_rx) = watch::channel(false);
    let writer = tokio::spawn(run(db.clone(), WriterConfig::default(), rx, stop_rx));
    let t0: i64 = 1_800_000_000_000;
    for k in 0..40 {
        tx.send(Record::Samples { t_ms: t0 + k * 15_000, values: vec![("outer.pv", 85.0)] }).await.unwrap();
    }
    // The same times again, in the same batch or a later one.
    for k in [0, 39] {
        tx.send(Record::Samples { t_ms: t0 + k * 15_000, values: vec![("outer.pv", 90.0)] }).await.unwrap();
    }
    // A record of two tags twice: one record lost, not two values.
    for _ in 0..2 {
        let values = vec![("outer.pv", 85.0), ("inner.out", 30.0)];
        tx.send(Record::Samples { t_ms: t0 + 40 * 15_000, values }).await.unwrap();
    }
    // A value that is not a number cannot be stored (SQLite would make it NULL): its record is
    // counted as lost too, the others of the record stored.
    let values = vec![("outer.pv", f64::NAN), ("inner.out", 31.0)];
    tx.send(Record::Samples { t_ms: t0 + 41 * 15_000, values }).await.unwrap();
    drop(tx);
    let _ = stop_tx.send(true);
    writer.await.unwrap();
    assert_eq!(queries::sample_count(&db, Some("outer.pv")).await.unwrap(), 41);
    assert_eq!(queries::sample_count(&db, Some("inner.out")).await.unwrap(), 2);
    let (source, raw) = queries::trend(&db, "outer.pv", t0, t0 + 600_000, 1000, 15_000).await.unwrap();
    assert_eq!(source, Source::Raw);
    assert!(raw.iter().all(|p| p.max == 85.0), "the first kept: {raw:?}");
    // Ten minutes in one point: the 1-min rollups, which must hold the same 40 samples.
    let (source, pts) = queries::trend(&db, "outer.pv", t0, t0 + 600_000, 1, 15_000).await.unwrap();
    assert_eq!(source, Source::Rollup1m);
    assert_eq!((pts[0].min, pts[0].max, pts[0].mean), (85.0, 85.0, 85.0), "{pts:?}");
    use std::sync::atomic::Ordering::Relaxed;
    assert_eq!(db.health.dropped.load(Relaxed), 4, "in records");
    // Each record counted once: 45 sent, 41 stored whole, 4 lost.
    assert_eq!(db.health.written.load(Relaxed), 41);
    let why = db.health.last_error.lock().unwrap().clone();
    assert!(why.contains("not a number (first outer.pv)"), "{why}");
    db.close().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_range_past_the_raw_retention_is_served_by_the_rollups_that_still_hold_it() {
    // Raw samples kept half a day, 1-min rollups a day, of three days: a spike on each day.
    let cfg = WriterConfig { retention_raw_days: 0.5, retention_1m_days: 1.0, ..WriterConfig::default() };
    let spikes = [6 * 240, 30 * 240, 54 * 240]; // 06:00 on days 1, 2 and 3 (h 6, 30 and 54)
    let (db, t0) = three_days("hist-retention", cfg, |k| if spikes.contains(&k) { 95.0 } else { 85.0 }).await;
    let h = |h: i64| t0 + h * 3_600_000;
    assert!(queries::sample_count(&db, Some("outer.pv")).await.unwrap() < 13 * 240, "raw samples were pruned");
    // 4 h at 500 points would be raw samples: on day 3 they are still there.
    let (source, pts) = queries::trend(&db, "outer.pv", h(64), h(68), 500, 15_000).await.unwrap();
    assert_eq!((source, pts.len()), (Source::Raw, 500));
    // Day 3's morning only has 1-min rollups left, days 1 and 2 only 1-h ones: served by those,
    // not empty.
    let (source, pts) = queries::trend(&db, "outer.pv", h(52), h(56), 500, 15_000).await.unwrap();
    assert_eq!(source, Source::Rollup1m);
    assert_eq!((pts.len(), pts.iter().map(|p| p.max).fold(f64::MIN, f64::max)), (240, 95.0));
    for day in [h(4), h(28)] {
        let (source, pts) = queries::trend(&db, "outer.pv", day, day + 4 * 3_600_000, 500, 15_000).await.unwrap();
        assert_eq!(source, Source::Rollup1h);
        assert_eq!((pts.len(), pts.iter().map(|p| p.max).fold(f64::MIN, f64::max)), (4, 95.0));
    }
    // Straddling the raw retention's edge (between 59 and 60 h): the whole range from the 1-min
    // rollups.
    let (source, pts) = queries::trend(&db, "outer.pv", h(58), h(61), 500, 15_000).await.unwrap();
    assert_eq!(source, Source::Rollup1m);
    assert_eq!(pts.len(), 180);
    db.close().await;
}

/// A tag that began inside a rollup row (a fresh install, a benchmark once its window fills):
/// the raw table holds every sample of that row, so a range ending inside it is made up from
/// the raw samples and holds none after its end, as the raw answer does.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_tag_that_began_inside_a_rollup_row_counts_only_the_samples_of_the_range() {
    let dir = crate::api::temp_dir("hist-late-start");
    let db = Db::open(&dir.join("h.db")).await.unwrap();
    let (tx, rx) = mpsc::channel(16);
    let (stop_tx, stop_rx) = watch::channel(false);
    let writer = tokio::spawn(run(db.clone(), WriterConfig::default(), rx, stop_rx));
    let t0: i64 = 1_800_000_000_000; // a whole minute and hour
    for (dt, v) in [(15_000, 85.0), (45_000, 99.0)] {
        tx.send(Record::Samples { t_ms: t0 + dt, values: vec![("outer.pv", v)] }).await.unwrap();
    }
    drop(tx);
    let _ = stop_tx.send(true);
    writer.await.unwrap();
    let (from, to) = (t0 - 560_000, t0 + 40_000);
    let (source, raw) = queries::trend(&db, "outer.pv", from, to, 2, 15_000).await.unwrap();
    assert_eq!(source, Source::Raw);
    assert_eq!(raw.iter().map(|p| p.max).fold(f64::MIN, f64::max), 85.0);
    let (source, pts) = queries::trend(&db, "outer.pv", from, to, 1, 15_000).await.unwrap();
    assert_eq!(source, Source::Rollup1m);
    assert_eq!(pts.iter().map(|p| (p.mean, p.max)).collect::<Vec<_>>(), [(85.0, 85.0)], "{pts:?}");
    // A range ending before the tag's first sample has no point, from any table.
    for max_points in [1, 500] {
        let (_, pts) = queries::trend(&db, "outer.pv", t0 - 3_600_000, t0 + 10_000, max_points, 15_000).await.unwrap();
        assert!(pts.is_empty(), "{max_points}: {pts:?}");
    }
    db.close().await;
}

/// The 1-min rollups kept no longer than the raw samples (which the configuration allows), or
/// a tag whose raw samples and 1-min rollups are all gone: an old range still comes from the
/// 1-h rollups, not empty because the next table was no better than the raw one.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_old_range_is_served_by_the_hourly_rollups_past_both_finer_tables() {
    let cfg = WriterConfig { retention_raw_days: 0.5, retention_1m_days: 0.5, ..WriterConfig::default() };
    let (db, t0) = three_days("hist-equal-retention", cfg, |k| if k == 6 * 240 { 95.0 } else { 85.0 }).await;
    let h = |h: i64| t0 + h * 3_600_000;
    let served = |(source, pts): (Source, Vec<queries::Point>)| {
        (source, pts.len(), pts.iter().map(|p| p.max).fold(f64::MIN, f64::max))
    };
    let got = queries::trend(&db, "outer.pv", h(4), h(8), 500, 15_000).await.unwrap();
    assert_eq!(served(got), (Source::Rollup1h, 4, 95.0));
    let mut conn = db.writer.acquire().await.unwrap();
    for table in ["samples", "samples_1m"] {
        sqlx::query(&format!("DELETE FROM {table}")).execute(&mut *conn).await.unwrap();
    }
    drop(conn);
    let got = queries::trend(&db, "outer.pv", h(4), h(8), 500, 15_000).await.unwrap();
    assert_eq!(served(got), (Source::Rollup1h, 4, 95.0));
    db.close().await;
}

/// Tags asked for together come from one table, so their points share bucket times: near the
/// raw retention's edge one tag (logged for days) would come from the 1-min rollups and another
/// (logged only since) from the raw samples, on a different grid.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tags_asked_for_together_share_one_table_and_bucket_times() {
    let cfg = WriterConfig { retention_raw_days: 0.5, retention_1m_days: 1.0, ..WriterConfig::default() };
    let dir = crate::api::temp_dir("hist-together");
    let db = Db::open(&dir.join("h.db")).await.unwrap();
    let (tx, rx) = mpsc::channel(1024);
    let (stop_tx, stop_rx) = watch::channel(false);
    let writer = tokio::spawn(run(db.clone(), cfg, rx, stop_rx));
    let t0: i64 = 1_800_000_000_000;
    let since = 60 * 240 + 120; // inner.pv from 60:30 on
    for k in 0..3 * 24 * 240 {
        let mut values = vec![("outer.pv", 85.0)];
        if k >= since {
            values.push(("inner.pv", 1040.0));
        }
        tx.send(Record::Samples { t_ms: t0 + k * 15_000, values }).await.unwrap();
    }
    drop(tx);
    let _ = stop_tx.send(true);
    writer.await.unwrap();
    let h = |h: i64| t0 + h * 3_600_000;
    // Alone, each comes from its own table …
    let (outer, _) = queries::trend(&db, "outer.pv", h(58), h(61), 500, 15_000).await.unwrap();
    let (inner, _) = queries::trend(&db, "inner.pv", h(58), h(61), 500, 15_000).await.unwrap();
    assert_eq!((outer, inner), (Source::Rollup1m, Source::Raw));
    // … together, from the coarser, on one grid.
    let both = queries::trends(&db, &["outer.pv", "inner.pv"], h(58), h(61), 500, 15_000).await.unwrap();
    assert_eq!((both[0].0, both[1].0), (Source::Rollup1m, Source::Rollup1m));
    let times: Vec<i64> = both[0].1.iter().map(|p| p.t_ms).collect();
    assert!(!both[1].1.is_empty());
    assert!(both[1].1.iter().all(|p| times.contains(&p.t_ms)), "inner.pv off outer.pv's grid");
    assert_eq!(both[1].1.len(), 30, "inner.pv's half hour, one point a minute");
    db.close().await;
}

#[tokio::test]
async fn user_changes_keep_an_admin_and_a_password_change_loses_to_a_reset() {
    let dir = crate::api::temp_dir("users-db");
    let db = Db::open(&dir.join("h.db")).await.unwrap();
    assert!(queries::put_user(&db, "root", "admin", "h-root", 1).await.unwrap());
    assert!(queries::put_user(&db, "vera", "viewer", "h-vera-1", 1).await.unwrap());
    // The last admin: neither demoted nor deleted; another admin makes both possible.
    assert!(!queries::put_user(&db, "root", "viewer", "h-root-2", 2).await.unwrap());
    assert_eq!(queries::user(&db, "root").await.unwrap().unwrap().hash, "h-root", "refused: nothing changed");
    assert_eq!(queries::delete_user(&db, "root").await.unwrap(), queries::Deleted::LastAdmin);
    assert_eq!(queries::delete_user(&db, "nobody").await.unwrap(), queries::Deleted::NotFound);
    assert!(queries::put_user(&db, "ada", "admin", "h-ada", 3).await.unwrap());
    assert!(queries::put_user(&db, "root", "engineer", "h-root-3", 4).await.unwrap());
    assert_eq!(queries::delete_user(&db, "ada").await.unwrap(), queries::Deleted::LastAdmin);
    assert_eq!(queries::delete_user(&db, "root").await.unwrap(), queries::Deleted::Yes);
    assert!(queries::user(&db, "root").await.unwrap().is_none());

    // Vera's password: only over the hash that was checked, only from a live session.
    let far = i64::MAX / 2;
    // An expired session goes with the next login.
    assert!(queries::put_session(&db, "s0", "vera", "h-vera-1", 1_000, 0).await.unwrap());
    // A login that checked a hash replaced meanwhile (an admin's reset) gets no session.
    assert!(!queries::put_session(&db, "s-stale", "vera", "h-vera-0", far, 1_000).await.unwrap());
    assert!(!queries::put_session(&db, "s-gone", "nobody", "h", far, 1_000).await.unwrap(), "no such user");
    assert!(queries::put_session(&db, "s1", "vera", "h-vera-1", far, 1_000).await.unwrap());
    let stored: i64 = sqlx::query_scalar("SELECT count(*) FROM sessions WHERE token_hash = 's0'")
        .fetch_one(&db.reader)
        .await
        .unwrap();
    assert_eq!(stored, 0, "the expired session is deleted");
    assert!(queries::session(&db, "s-stale", 0).await.unwrap().is_none());
    assert!(queries::put_session(&db, "s2", "vera", "h-vera-1", far, 1_000).await.unwrap());
    assert!(!queries::set_password(&db, "vera", "h-stale", "h-vera-2", "s1").await.unwrap(), "reset meanwhile");
    assert!(!queries::set_password(&db, "vera", "h-vera-1", "h-vera-2", "s9").await.unwrap(), "session gone");
    assert_eq!(queries::user(&db, "vera").await.unwrap().unwrap().hash, "h-vera-1");
    assert!(queries::session(&db, "s2", 0).await.unwrap().is_some(), "refusals end no session");
    assert!(queries::set_password(&db, "vera", "h-vera-1", "h-vera-2", "s1").await.unwrap());
    assert_eq!(queries::user(&db, "vera").await.unwrap().unwrap().hash, "h-vera-2");
    assert!(queries::session(&db, "s1", 0).await.unwrap().is_some(), "the asking session goes on");
    assert!(queries::session(&db, "s2", 0).await.unwrap().is_none(), "the others end");
    let users = queries::users(&db, 0).await.unwrap();
    let rows: Vec<(&str, &str, i64)> = users.iter().map(|u| (u.name.as_str(), u.role.as_str(), u.sessions)).collect();
    assert_eq!(rows, [("ada", "admin", 0), ("vera", "viewer", 1)]);
    db.close().await;
}
