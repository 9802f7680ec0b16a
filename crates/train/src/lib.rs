//! Two-stage StrataVLA training (paper Appendix "Two-Stage Optimization", "Router Warm-up and
//! Weak Supervision"): parameters and stages ([`params`]), AdamW groups and schedules
//! ([`optim`]), the loss ([`forward`]), weak router labels ([`labels`]), crash-safe files ([`io`]).

pub mod forward;
pub mod io;
pub mod labels;
pub mod optim;
pub mod params;
