//! Offline runner speed: 24 h of line time (5760 inner samples, 368 640 simulator steps with two
//! gauges reading a lane each) under CGPC, from the shipped nominal scenario with its automatic
//! two-step commissioning. Target: ≤ 0.5 s wall in the release profile.
//!
//! Run: `cargo bench --bench simulate`.

use criterion::{Criterion, criterion_group, criterion_main};
use filmline::config::{DEFAULT_TOML, parse_table};
use filmline::runner::{ControllerKind, RunOptions, run};
use filmline::scenario::Scenario;
use std::hint::black_box;
use std::path::Path;

fn bench(c: &mut Criterion) {
    let base = parse_table(DEFAULT_TOML).expect("shipped config");
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/nominal.toml");
    let scenario = Scenario::load(&path, &base).expect("nominal scenario");
    let opts = RunOptions { duration_s: Some(24.0 * 3600.0), keep_rows: false };
    let mut g = c.benchmark_group("simulate");
    g.sample_size(20);
    for kind in [ControllerKind::Cgpc, ControllerKind::Pi, ControllerKind::Gpc] {
        g.bench_function(format!("24h_{kind:?}").to_lowercase(), |b| {
            b.iter(|| {
                let out = run(black_box(&scenario), kind, opts).expect("run");
                assert_eq!(out.report.sim_s, 24.0 * 3600.0);
                out.report.thin.iae
            })
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
