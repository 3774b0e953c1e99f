//! Planning metrics computed on the host: the PDM-style proposal scorer (`pdm`) and the
//! NAVSIM proposal simulator it scores through (`sim`), the
//! displacement error (`ade`), the Waymo rater feedback score (`rfs`), the scene-token
//! diagnostics (`tokens`) and the AUC the scorer's diagnostics use (`auc`).
pub mod ade;
pub mod auc;
pub mod pdm;
pub mod rfs;
pub mod savgol;
pub mod sim;
pub mod tokens;
