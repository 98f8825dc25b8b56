//! filmline: a supervisory HMI server running cascade generalized predictive control (CGPC) of
//! film thickness on a biaxial (BOPET) film line.
//!
//! * [`control`]: the pure control core (CARIMA models, GPC with constraints, VFF-RLS, cascade
//!   coordination, loop modes, PI baseline).
//! * [`cli`]: the command line (`filmline design`, `filmline identify`, …).

pub mod cli;
pub mod control;
