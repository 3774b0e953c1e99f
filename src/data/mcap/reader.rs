//! Streaming sample reader: iterates an MCAP file's messages in file order (one chunk in
//! memory at a time), groups them into samples by log time, and decodes each sample's images
//! only when it is handed out.
//!
//! Grouping: a group opens at the first image / mask / ntr-plan message; later such messages
//! join while their log time is within `tolerance_ns` of the group's first one and their slot
//! (one image per camera, ...) is free. Calibrations, extrinsics and poses are side streams:
//! the latest calibration per camera is taken, poses are interpolated.
//!
//! Two layouts (docs/data.md#mcap-layout): ntr files carry `/ego/state` and `/plan/expert` in
//! each group; other tools' files (nuScenes-to-MCAP style) carry only images and poses, and the
//! ego state and future trajectory are derived from the pose stream, so a sample is handed out
//! only once the poses reach `horizon * dt` past it.
use super::data_err;
use super::file::FileReader;
use super::options::{quiet, ReadOptions, ReadReport};
use crate::data::sample::*;
use crate::error::{Error, Result};
use std::collections::VecDeque;
use std::path::{Path, PathBuf};

/// `open_samples`' iterator. Memory stays bounded by one chunk plus the pending window.
pub struct SampleStream {
    files: VecDeque<PathBuf>,
    opts: ReadOptions,
    current: Option<FileReader>,
    report: ReadReport,
    done: bool,
}

/// The `.mcap` files below a directory (recursively, sorted by path), or the file itself.
pub fn mcap_files(path: &Path) -> Result<Vec<PathBuf>> {
    if path.is_dir() {
        let mut v = Vec::new();
        collect_mcap(path, &mut v)?;
        v.sort();
        if v.is_empty() {
            return Err(data_err(format!(
                "{}: no .mcap files in directory or its subdirectories",
                path.display()
            )));
        }
        Ok(v)
    } else if path.is_file() {
        Ok(vec![path.to_path_buf()])
    } else {
        Err(data_err(format!(
            "{}: no such file or directory",
            path.display()
        )))
    }
}

/// Every `.mcap` below `dir` (a dataset root holds train/val/test subdirectories).
fn collect_mcap(dir: &Path, out: &mut Vec<PathBuf>) -> Result<()> {
    for e in std::fs::read_dir(dir).map_err(Error::io(dir))? {
        let p = e.map_err(Error::io(dir))?.path();
        if p.is_dir() {
            collect_mcap(&p, out)?;
        } else if p.extension().is_some_and(|x| x == "mcap") {
            out.push(p);
        }
    }
    Ok(())
}

/// Open a `.mcap` file, or every `.mcap` file below a directory (sorted by path).
pub fn open_samples(path: &Path, opts: &ReadOptions) -> Result<SampleStream> {
    Ok(SampleStream {
        files: mcap_files(path)?.into(),
        opts: opts.clone(),
        current: None,
        report: ReadReport::default(),
        done: false,
    })
}

impl SampleStream {
    pub fn report(&self) -> &ReadReport {
        &self.report
    }
    pub fn into_report(self) -> ReadReport {
        self.report
    }
}

impl Iterator for SampleStream {
    type Item = Result<Sample>;
    fn next(&mut self) -> Option<Result<Sample>> {
        while !self.done {
            if self.current.is_none() {
                let path = self.files.pop_front()?;
                self.report.files.push(path.clone());
                match FileReader::open(&path, &self.opts, &mut self.report) {
                    Ok(r) => self.current = Some(r),
                    Err(e) => match self.fail(path, e) {
                        Some(e) => return Some(Err(e)),
                        None => continue,
                    },
                }
            }
            let r = self.current.as_mut().unwrap();
            match r.next_sample(&mut self.report) {
                Some(Ok(s)) => {
                    self.report.samples += 1;
                    return Some(Ok(s));
                }
                Some(Err(e)) => {
                    let path = r.path.clone();
                    self.current = None;
                    if let Some(e) = self.fail(path, e) {
                        return Some(Err(e));
                    }
                }
                None => self.current = None,
            }
        }
        None
    }
}

impl SampleStream {
    /// Skip the file (returns None) or end the stream with the error.
    fn fail(&mut self, path: PathBuf, e: Error) -> Option<Error> {
        if self.opts.skip_bad_files {
            let msg = match e {
                Error::Data(m) => m,
                other => other.to_string(),
            };
            if !quiet(&self.opts) {
                eprintln!("ntr: skipping bad file: {msg}");
            }
            self.report.skipped_files.push((path, msg));
            None
        } else {
            self.done = true;
            Some(e)
        }
    }
}
