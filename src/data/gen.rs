//! `ntr gen-data` and the embedded default dataset (placeholder until the MCAP writer lands).
