//! Planning metrics computed on the host: the PDM-style proposal scorer (`pdm`) and the
//! displacement error (`ade`).
pub mod ade;
pub mod pdm;
