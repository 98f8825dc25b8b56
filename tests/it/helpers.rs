//! Shared test fixtures: a cascade configuration close to the paper's and a linear line.

use filmline::control::Scaling;
use filmline::control::cascade::{
    Algorithm, Cascade, CascadeConfig, CascadeInput, LoopConfig, ModelSpec, SpeedReadBack,
};
use filmline::control::design::Plant;
use filmline::control::rls::{GainSign, ModelChecks, RlsConfig};
use filmline::control::{Carima, GpcTuning};

/// Nominal operating point of the test line.
pub const THICK_UM: f64 = 1040.0;
pub const THIN_UM: f64 = 85.0;
pub const SPEED: f64 = 30.0;

pub fn test_config() -> CascadeConfig {
    let rls = |na, nb, delay| RlsConfig {
        na,
        nb,
        delay,
        beta_min: 0.8,
        sigma0: 0.05,
        p0: 10.0,
        trace_max: 1000.0,
        excitation_min: 1e-4,
        dead_zone: 0.0,
    };
    CascadeConfig {
        inner_period_s: 15.0,
        outer_period_s: 120.0,
        algorithm: Algorithm::Gpc,
        drum_to_gauge1_m: None,
        inner: LoopConfig {
            scaling: Scaling { pv_nominal: THICK_UM, out_nominal: SPEED },
            out_min: 20.0,
            out_max: 40.0,
            out_rate_max: 0.6,
            sp_min: 800.0,
            sp_max: 1300.0,
            setpoint: THICK_UM,
            tuning: GpcTuning::PAPER_INNER,
            model: ModelSpec { a: vec![1.0, -0.5, 0.0], b: vec![-0.5, 0.0, 0.0], delay: 2 },
            rls: rls(2, 3, 2),
            checks: ModelChecks {
                gain_sign: GainSign::Negative,
                gain_min_abs: 0.2,
                gain_max_abs: 5.0,
                pole_radius_max: 0.995,
                inverse_response_max: 0.1,
            },
            identification: true,
            sp_tracks_pv: false,
            max_bad_samples: 4,
            pi_tau_c_s: None,
        },
        outer: LoopConfig {
            scaling: Scaling { pv_nominal: THIN_UM, out_nominal: THICK_UM },
            out_min: 850.0,
            out_max: 1250.0,
            out_rate_max: 30.0,
            sp_min: 60.0,
            sp_max: 110.0,
            setpoint: THIN_UM,
            tuning: GpcTuning::PAPER_OUTER,
            model: ModelSpec { a: vec![1.0, -0.05, 0.0], b: vec![0.45, 0.5, 0.0, 0.0], delay: 2 },
            rls: rls(2, 4, 2),
            checks: ModelChecks {
                gain_sign: GainSign::Positive,
                gain_min_abs: 0.2,
                gain_max_abs: 5.0,
                pole_radius_max: 0.995,
                inverse_response_max: 0.1,
            },
            identification: true,
            sp_tracks_pv: false,
            max_bad_samples: 2,
            pi_tau_c_s: None,
        },
    }
}

/// A linear line in percent deviations: thick% = inner plant(speed%), thin% = thick% delayed by
/// 6 inner samples, plus optional additive disturbances.
#[derive(Clone)]
pub struct LinearLine {
    inner: Plant,
    transport: Vec<f64>,
    pub speed_applied: f64,
    pub thick_disturbance_pct: f64,
    pub thin_disturbance_pct: f64,
    pub speed_max: f64,
    /// What the line reads back, and how far the read-back is from the speed applied (a
    /// measured speed that lags it, or is noisy).
    pub read_back: SpeedReadBack,
    pub read_back_offset: f64,
}

impl LinearLine {
    pub fn new() -> Self {
        let inner = Plant::new(&Carima::new(&[1.0, -0.6], &[-0.4], 2).unwrap());
        Self {
            inner,
            transport: vec![0.0; 6],
            speed_applied: SPEED,
            thick_disturbance_pct: 0.0,
            thin_disturbance_pct: 0.0,
            speed_max: f64::INFINITY,
            read_back: SpeedReadBack::Setpoint,
            read_back_offset: 0.0,
        }
    }
    pub fn speed(&self) -> f64 {
        self.speed_applied
    }
    pub fn thick_um(&self) -> f64 {
        THICK_UM * (1.0 + (self.inner.output() + self.thick_disturbance_pct) / 100.0)
    }
    pub fn thin_um(&self) -> f64 {
        THIN_UM * (1.0 + (self.transport[5] + self.thin_disturbance_pct) / 100.0)
    }
    /// Measures, runs one cascade sample and applies its speed.
    pub fn step(&mut self, c: &mut Cascade) -> (f64, f64) {
        let (thick, thin) = (self.thick_um(), self.thin_um());
        self.step_with(c, Some(thick), Some(thin))
    }
    pub fn step_with(&mut self, c: &mut Cascade, thick: Option<f64>, thin: Option<f64>) -> (f64, f64) {
        let r = c.step(CascadeInput {
            thick_um: thick,
            thin_um: thin,
            speed_applied: self.speed_applied + self.read_back_offset,
            read_back: self.read_back,
        });
        let cmd = r.speed_cmd.min(self.speed_max);
        self.speed_applied = cmd;
        let th_pct = self.inner.output() + self.thick_disturbance_pct;
        self.transport.rotate_right(1);
        self.transport[0] = th_pct;
        self.inner.apply(100.0 * (cmd - SPEED) / SPEED);
        (self.thick_um(), self.thin_um())
    }
}
