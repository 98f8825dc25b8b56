//! Production-report benchmark (not a timed test): `cargo bench --bench report`.
//!
//! Fills a temporary historian with 7 days of line time: a control sample every 15 s
//! (40 320 of them) of every tag, as the control task logs them, through the history writer. Then
//! times what `GET /api/v1/report` does for the last 8 h, 24 h and 7 d: the seven raw-series
//! queries and `report::build` (not the JSON), 10 runs each; then the dashboard's trend query
//! (`queries::trend`, one chart's four tags at 800 points) over 1 h, 24 h and 7 d less an hour;
//! then the start-up's `queries::latest_time`. Prints three tables; the figures go to
//! BENCHMARKS.md by hand with the date.

use filmline::history::{Db, Record, TAGS, queries, writer};
use filmline::report::{ReportInput, SERIES_TAGS, build};
use std::time::Instant;

const PERIOD_MS: i64 = 15_000;
const DAY_MS: i64 = 86_400_000;

fn main() {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().expect("runtime");
    rt.block_on(async {
        let dir = std::env::temp_dir().join(format!("filmline-bench-report-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let path = dir.join("history.db");
        let db = Db::open(&path).await.expect("open");
        let (tx, rx) = tokio::sync::mpsc::channel(4096);
        let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
        let w = tokio::spawn(writer::run(db.clone(), writer::WriterConfig::default(), rx, stop_rx));
        let (t0_ms, ticks) = (1_800_000_000_000i64, 7 * DAY_MS / PERIOD_MS);
        let fill = Instant::now();
        for k in 0..ticks {
            let t = t0_ms + k * PERIOD_MS;
            let wobble = ((k as f64) * 0.01).sin();
            let values = TAGS
                .iter()
                .map(|(tag, _)| {
                    let v = match *tag {
                        "outer.pv" | "thin.scan" => 85.0 + 0.3 * wobble,
                        "outer.sp" => 85.0,
                        "inner.pv" => 1040.4 + 4.0 * wobble,
                        "inner.sp" | "outer.out" => 1040.4,
                        "inner.out" | "drive.speed" | "drive.applied" => 30.0 + 0.1 * wobble,
                        "outer.mode" => 1.0,
                        "inner.mode" => 2.0,
                        _ => 0.5,
                    };
                    (*tag, v)
                })
                .collect();
            tx.send(Record::Samples { t_ms: t, values }).await.expect("writer");
        }
        let _ = stop_tx.send(true);
        drop(tx);
        w.await.expect("writer task");
        let fill_s = fill.elapsed().as_secs_f64();
        let rows = queries::sample_count(&db, None).await.expect("count");
        println!("filled {rows} samples ({ticks} ticks × {} tags) in {fill_s:.1} s", TAGS.len());
        println!("| report period | samples per tag | median | max |");
        println!("|---|---|---|---|");
        let to = t0_ms + ticks * PERIOD_MS;
        for (name, span) in [("8 h", DAY_MS / 3), ("24 h", DAY_MS), ("7 d", 7 * DAY_MS)] {
            let mut times = Vec::new();
            let mut n = 0;
            for _ in 0..10 {
                let t = Instant::now();
                let series = queries::samples(&db, &SERIES_TAGS, to - span, to).await.expect("query");
                let r = build(&ReportInput::from_series(&series, &[], 15.0));
                times.push(t.elapsed().as_secs_f64() * 1000.0);
                n = r.samples;
                assert_eq!(r.thin.samples as usize, n, "every sample joined");
            }
            times.sort_by(f64::total_cmp);
            println!("| {name} | {n} | {:.1} ms | {:.1} ms |", times[times.len() / 2], times[times.len() - 1]);
        }
        // The dashboard's trends: one chart's four tags at 800 points, ends not on a rollup row's
        // boundary (so the partial rows at both ends come from the raw samples).
        println!();
        println!("| trend window (4 tags, 800 points) | source | median | max |");
        println!("|---|---|---|---|");
        for (name, span) in [("1 h", DAY_MS / 24), ("24 h", DAY_MS), ("7 d", 7 * DAY_MS - 3_600_000)] {
            let (from, end) = (to - span - 90_500, to - 90_500);
            let mut times = Vec::new();
            let mut source = None;
            for _ in 0..10 {
                let t = Instant::now();
                for tag in ["outer.pv", "outer.sp", "outer.out", "thin.scan"] {
                    let (s, pts) = queries::trend(&db, tag, from, end, 800, PERIOD_MS).await.expect("trend");
                    assert!(!pts.is_empty() && pts.len() <= 800);
                    source = Some(s);
                }
                times.push(t.elapsed().as_secs_f64() * 1000.0);
            }
            times.sort_by(f64::total_cmp);
            println!(
                "| {name} | {:?} | {:.1} ms | {:.1} ms |",
                source.expect("ran"),
                times[times.len() / 2],
                times[times.len() - 1]
            );
        }
        // What a restart asks first: the newest stored time (line time resumes after it).
        let mut times = Vec::new();
        for _ in 0..10 {
            let t = Instant::now();
            let latest = queries::latest_time(&db).await.expect("latest");
            times.push(t.elapsed().as_secs_f64() * 1000.0);
            assert_eq!(latest, Some(to - PERIOD_MS));
        }
        times.sort_by(f64::total_cmp);
        println!();
        println!("| start-up: newest stored time ({rows} samples) | median | max |");
        println!("|---|---|---|");
        println!("| `queries::latest_time` | {:.2} ms | {:.2} ms |", times[times.len() / 2], times[times.len() - 1]);
        db.close().await;
        let _ = std::fs::remove_dir_all(&dir);
    });
}
