//! bas-eval: the paper's evaluation on the simulated world. A learned reference carrier (a
//! behaviour-cloned policy, candle) plays the frozen VLA; triplet collection makes the method's
//! training data from its rollouts; calibration backends (in process or over `bas serve`) sit
//! between the carrier and the arm; campaigns run tasks x conditions x treatments x seeds,
//! resumably, and summarise them with Wilson intervals.

pub mod campaign;
pub mod carrier;
pub mod plots;
pub mod report;
pub mod rollout;
pub mod runner;
pub mod training;
