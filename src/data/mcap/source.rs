//! Where a file's messages come from, in log-time order when the file allows it.
//!
//! A file with an intact summary (its CRC matches and every chunk index points at a chunk
//! record that agrees with it) is read through the mcap crate's indexed reader in log-time
//! order: chunks are loaded one at a time in order of their first log time, and a chunk stays
//! decompressed only while it still holds unread messages, so memory is one chunk plus the
//! chunks that overlap it in time (all of them for a file written topic by topic). The indexed
//! reader does not check chunk CRCs, so this module does (the chunk header's CRC of the
//! uncompressed records, computed while decompressing).
//!
//! Any other file (no summary, a cut or corrupt one, no chunk indexes) is read in file order
//! up to its data end record, and `fallback` says why.
use mcap::sans_io::indexed_reader::ReadOrder;
use mcap::sans_io::{IndexedReadEvent, IndexedReader, IndexedReaderOptions};
use mcap::{McapError, Message};
use std::borrow::Cow;
use std::collections::HashMap;
use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::Path;
use std::sync::{Arc, Mutex};

/// A chunk as its record header describes it (for CRC checks and error messages).
#[derive(Clone, Copy, Debug)]
pub struct ChunkInfo {
    pub start_offset: u64,
    pub start_time: u64,
    pub end_time: u64,
    crc: u32,
}

pub struct SourceError {
    pub err: McapError,
    /// The chunk being read when the error happened (indexed reading only).
    pub chunk: Option<ChunkInfo>,
}

/// One file's messages: through its chunk indexes in log-time order, or in file order.
pub enum MessageSource {
    /// File order; with the summary when it is intact but has no chunk indexes.
    Linear(
        Box<mcap::io::MessageReader<BufReader<File>>>,
        Option<Box<mcap::Summary>>,
    ),
    Indexed(Box<Indexed>),
}

pub struct Indexed {
    file: File,
    reader: IndexedReader,
    summary: mcap::Summary,
    /// Chunk header by compressed-data offset (what the indexed reader asks for).
    chunks: HashMap<u64, ChunkInfo>,
    current: Option<ChunkInfo>,
    buf: Vec<u8>,
    crc: Arc<Mutex<Option<u32>>>,
}

/// Why a file is not an MCAP file (None: it starts with the MCAP magic).
pub fn not_mcap(path: &Path) -> std::io::Result<Option<String>> {
    let f = File::open(path)?;
    let size = f.metadata()?.len();
    if size == 0 {
        return Ok(Some("empty file (0 bytes)".into()));
    }
    let mut head = Vec::new();
    f.take(8).read_to_end(&mut head)?;
    let n = head.len();
    Ok(if head[..n] != mcap::MAGIC[..n] {
        Some(format!(
            "{size} bytes that do not start with the MCAP magic"
        ))
    } else if n < 8 {
        Some(format!("{size} bytes, shorter than the MCAP magic"))
    } else {
        None
    })
}

/// The summary, when it is intact, and each chunk's header; Err says what is wrong with it.
pub fn checked_summary(path: &Path) -> Result<(mcap::Summary, HashMap<u64, ChunkInfo>), String> {
    let mut f = File::open(path).map_err(|e| e.to_string())?;
    let size = f.metadata().map_err(|e| e.to_string())?.len();
    // Footer: opcode, length, summary_start, summary_offset_start, crc, then the end magic.
    const FOOTER: u64 = 1 + 8 + 8 + 8 + 4 + 8;
    if size < 8 + FOOTER {
        return Err("no footer (file too short)".into());
    }
    let mut foot = [0u8; FOOTER as usize];
    f.seek(SeekFrom::Start(size - FOOTER))
        .and_then(|_| f.read_exact(&mut foot))
        .map_err(|e| e.to_string())?;
    if foot[0] != mcap::records::op::FOOTER || &foot[29..] != mcap::MAGIC {
        return Err("no footer at the end (truncated file?)".into());
    }
    let u64_at = |b: &[u8], i: usize| u64::from_le_bytes(b[i..i + 8].try_into().unwrap());
    let summary_start = u64_at(&foot, 9);
    let saved_crc = u32::from_le_bytes(foot[25..29].try_into().unwrap());
    if summary_start == 0 {
        return Err("the file has no summary section".into());
    }
    if summary_start >= size - FOOTER {
        return Err(format!(
            "corrupt footer (summary start {summary_start} past the footer)"
        ));
    }
    if saved_crc != 0 {
        // The CRC covers the summary section and the footer up to its own crc field.
        let mut bytes = vec![0u8; (size - 12 - summary_start) as usize];
        f.seek(SeekFrom::Start(summary_start))
            .and_then(|_| f.read_exact(&mut bytes))
            .map_err(|e| e.to_string())?;
        let crc = crc32fast::hash(&bytes);
        if crc != saved_crc {
            return Err(format!(
                "corrupt summary (CRC {crc:08x}, the footer says {saved_crc:08x})"
            ));
        }
    }
    let summary = read_summary(&mut f, size)
        .map_err(|e| format!("corrupt summary: {e}"))?
        .ok_or("the file has no summary section")?;
    let mut chunks = HashMap::new();
    for c in &summary.chunk_indexes {
        let info = chunk_header(&mut f, c, summary_start).map_err(|e| {
            format!(
                "corrupt summary: chunk index at byte {}: {e}",
                c.chunk_start_offset
            )
        })?;
        let data = c.compressed_data_offset().map_err(|e| e.to_string())?;
        chunks.insert(data, info);
    }
    Ok((summary, chunks))
}

fn read_summary(f: &mut File, size: u64) -> Result<Option<mcap::Summary>, McapError> {
    let mut r = mcap::sans_io::SummaryReader::new_with_options(
        mcap::sans_io::SummaryReaderOptions::default().with_file_size(size),
    );
    while let Some(ev) = r.next_event() {
        match ev? {
            mcap::sans_io::SummaryReadEvent::ReadRequest(n) => {
                let got = f.read(r.insert(n))?;
                r.notify_read(got);
            }
            mcap::sans_io::SummaryReadEvent::SeekRequest(to) => {
                let p = f.seek(to)?;
                r.notify_seeked(p);
            }
        }
    }
    Ok(r.finish())
}

/// Reads the chunk record header an index points at and checks that the two agree.
fn chunk_header(
    f: &mut File,
    c: &mcap::records::ChunkIndex,
    data_end: u64,
) -> Result<ChunkInfo, String> {
    let fixed = 1 + 8 + 8 + 8 + 8 + 4 + 4;
    let mut h = vec![0u8; fixed + c.compression.len() + 8];
    if c.chunk_start_offset.saturating_add(c.chunk_length) > data_end {
        return Err("chunk extends past the data section".into());
    }
    f.seek(SeekFrom::Start(c.chunk_start_offset))
        .and_then(|_| f.read_exact(&mut h))
        .map_err(|e| e.to_string())?;
    let u64_at = |i: usize| u64::from_le_bytes(h[i..i + 8].try_into().unwrap());
    let compression_len = u32::from_le_bytes(h[37..41].try_into().unwrap()) as usize;
    let agrees = h[0] == mcap::records::op::CHUNK
        && u64_at(1) + 9 == c.chunk_length
        && u64_at(9) == c.message_start_time
        && u64_at(17) == c.message_end_time
        && u64_at(25) == c.uncompressed_size
        && compression_len == c.compression.len()
        && &h[fixed..fixed + compression_len] == c.compression.as_bytes()
        && u64_at(fixed + compression_len) == c.compressed_size;
    if !agrees {
        return Err("the chunk record there does not match its index".into());
    }
    Ok(ChunkInfo {
        start_offset: c.chunk_start_offset,
        start_time: c.message_start_time,
        end_time: c.message_end_time,
        crc: u32::from_le_bytes(h[33..37].try_into().unwrap()),
    })
}

/// The built-in decompressors, plus a CRC of what they produce (the indexed reader hands a
/// whole chunk to one call, so this decodes it at once and then hands the bytes out).
struct CrcDecompressor {
    name: &'static str,
    out: Vec<u8>,
    pos: usize,
    started: bool,
    crc: Arc<Mutex<Option<u32>>>,
}

impl mcap::sans_io::decompressor::Decompressor for CrcDecompressor {
    fn next_read_size(&self) -> usize {
        0
    }
    fn decompress(
        &mut self,
        src: &[u8],
        dst: &mut [u8],
    ) -> mcap::McapResult<mcap::sans_io::decompressor::DecompressResult> {
        let mut consumed = 0;
        if !self.started {
            let bad = |e: std::io::Error| McapError::DecompressionError(e.to_string());
            self.out = match self.name {
                "zstd" => zstd::stream::decode_all(src).map_err(bad)?,
                _ => {
                    let mut v = Vec::with_capacity(dst.len());
                    lz4::Decoder::new(src)
                        .and_then(|mut d| d.read_to_end(&mut v))
                        .map_err(bad)?;
                    v
                }
            };
            *self.crc.lock().unwrap() = Some(crc32fast::hash(&self.out));
            self.started = true;
            consumed = src.len();
        }
        let n = dst.len().min(self.out.len() - self.pos);
        dst[..n].copy_from_slice(&self.out[self.pos..self.pos + n]);
        self.pos += n;
        Ok(mcap::sans_io::decompressor::DecompressResult { consumed, wrote: n })
    }
    fn reset(&mut self) -> mcap::McapResult<()> {
        self.out.clear();
        self.pos = 0;
        self.started = false;
        Ok(())
    }
    fn name(&self) -> &'static str {
        self.name
    }
}

impl MessageSource {
    /// The indexed source when the summary allows it, else file order; the `String` says why
    /// the file is read in file order.
    pub fn open(path: &Path) -> std::io::Result<(MessageSource, Option<String>)> {
        let linear = |why: String, summary| -> std::io::Result<(MessageSource, Option<String>)> {
            let options = mcap::sans_io::LinearReaderOptions::default()
                .with_prevalidate_chunk_crcs(true)
                .with_validate_data_section_crc(true)
                .with_record_length_limit(1 << 30)
                // Stop at the data end record: a cut or corrupt summary loses no message.
                .with_skip_end_magic(true);
            let src = BufReader::with_capacity(1 << 20, File::open(path)?);
            let msgs = mcap::io::MessageReader::new_with_options(src, options);
            Ok((MessageSource::Linear(Box::new(msgs), summary), Some(why)))
        };
        let (summary, chunks) = match checked_summary(path) {
            Ok(s) => s,
            Err(why) => return linear(why, None),
        };
        let messages = summary.stats.as_ref().map_or(1, |s| s.message_count);
        if summary.chunk_indexes.is_empty() && messages > 0 {
            let why = "the summary has no chunk indexes".into();
            return linear(why, Some(Box::new(summary)));
        }
        let opts = IndexedReaderOptions::new()
            .with_order(ReadOrder::LogTime)
            .with_record_length_limit(1 << 30);
        let mut reader = match IndexedReader::new_with_options(&summary, opts) {
            Ok(r) => r,
            Err(e) => return linear(format!("unusable chunk indexes: {e}"), None),
        };
        let crc = Arc::new(Mutex::new(None));
        for name in ["zstd", "lz4"] {
            reader
                .add_decompressor(CrcDecompressor {
                    name,
                    out: Vec::new(),
                    pos: 0,
                    started: false,
                    crc: crc.clone(),
                })
                .expect("decompressor names are not empty");
        }
        let indexed = Indexed {
            file: File::open(path)?,
            reader,
            summary,
            chunks,
            current: None,
            buf: Vec::new(),
            crc,
        };
        Ok((MessageSource::Indexed(Box::new(indexed)), None))
    }

    /// The summary's channels, when the file has an intact summary.
    pub fn channels(&self) -> Option<impl Iterator<Item = &mcap::Channel<'static>>> {
        let summary = match self {
            MessageSource::Indexed(x) => Some(&x.summary),
            MessageSource::Linear(_, s) => s.as_deref(),
        };
        summary.map(|s| s.channels.values().map(|c| c.as_ref()))
    }

    pub fn next_message(&mut self) -> Option<Result<Message<'static>, SourceError>> {
        match self {
            MessageSource::Linear(m, _) => m
                .next()
                .map(|r| r.map_err(|err| SourceError { err, chunk: None })),
            MessageSource::Indexed(x) => x.next_message(),
        }
    }
}

impl Indexed {
    fn next_message(&mut self) -> Option<Result<Message<'static>, SourceError>> {
        loop {
            let fail = |err, chunk| Some(Err(SourceError { err, chunk }));
            let ev = match self.reader.next_event()? {
                Ok(ev) => ev,
                Err(err) => return fail(err, self.current),
            };
            match ev {
                IndexedReadEvent::Message { header, data } => {
                    let Some(channel) = self.summary.channels.get(&header.channel_id) else {
                        let err = McapError::UnknownChannel(header.sequence, header.channel_id);
                        return fail(err, self.current);
                    };
                    return Some(Ok(Message {
                        channel: channel.clone(),
                        sequence: header.sequence,
                        log_time: header.log_time,
                        publish_time: header.publish_time,
                        data: Cow::Owned(data.to_vec()),
                    }));
                }
                IndexedReadEvent::ReadChunkRequest { offset, length } => {
                    let info = self.chunks.get(&offset).copied();
                    self.current = info;
                    self.buf.resize(length, 0);
                    let read = self
                        .file
                        .seek(SeekFrom::Start(offset))
                        .and_then(|_| self.file.read_exact(&mut self.buf));
                    if let Err(e) = read {
                        return fail(e.into(), info);
                    }
                    *self.crc.lock().unwrap() = None;
                    if let Err(err) = self.reader.insert_chunk_record_data(offset, &self.buf) {
                        return fail(err, info);
                    }
                    // Uncompressed chunks are not decompressed: their CRC is of the bytes read.
                    let calculated =
                        (*self.crc.lock().unwrap()).unwrap_or_else(|| crc32fast::hash(&self.buf));
                    let saved = info.map_or(0, |c| c.crc);
                    if saved != 0 && saved != calculated {
                        return fail(McapError::BadChunkCrc { saved, calculated }, info);
                    }
                }
            }
        }
    }
}
