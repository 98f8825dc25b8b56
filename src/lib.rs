//! filmline: a supervisory HMI server running cascade generalized predictive control (CGPC) of
//! film thickness on a biaxial (BOPET) film line.
//!
//! * [`control`]: the pure control core (CARIMA models, GPC with constraints, VFF-RLS, cascade
//!   coordination, loop modes, PI baseline).
//! * [`cli`]: the command line (`filmline design`, `filmline identify`, …).
//!
//! ```
//! use filmline::control::{Carima, Constraints, GpcTuning, design::design};
//!
//! // Camacho & Bordons: (1 − 0.8q⁻¹) y(t) = (0.4 + 0.6q⁻¹) u(t−1), N = Nu = 3, λ = 0.8.
//! let model = Carima::new(&[1.0, -0.8], &[0.4, 0.6], 1)?;
//! let tuning = GpcTuning { n1: 1, n2: 3, nu: 3, lambda: 0.8, alpha: 0.0 };
//! let d = design(&model, tuning, Constraints::NONE, 5)?;
//! assert!((d.gain[0] - 0.133391).abs() < 1e-6);
//! assert!((d.closed_loop.y[2] - 0.713005).abs() < 1e-6);
//! # Ok::<(), filmline::control::ControlError>(())
//! ```

pub mod api;
pub mod app;
pub mod can;
pub mod cli;
pub mod config;
pub mod control;
pub mod history;
pub mod plant;
pub mod report;
pub mod rng;
pub mod runner;
pub mod runtime;
pub mod scenario;
