//! Copy every record of an MCAP file through the mcap crate's reader and writer, with new
//! messages merged in at their log times.
use crate::data::mcap::{mcap_options, WriterOptions};
use crate::{Error, Result};
use mcap::records::{MessageHeader, Record};
use std::collections::{BTreeMap, HashMap};
use std::io::Cursor;
use std::path::Path;

/// A channel the copy adds (created at its first message).
pub struct NewChannel {
    pub topic: &'static str,
    /// Schema name, encoding and bytes; `None` for schema-less messages.
    pub schema: Option<(String, String, Vec<u8>)>,
    pub message_encoding: &'static str,
}

/// A message the copy adds on `channels[channel]`.
pub struct NewMessage {
    pub log_time: u64,
    pub channel: usize,
    pub data: Vec<u8>,
}

#[derive(Clone, Debug, Default, PartialEq)]
pub struct CopyCounts {
    /// Input messages, attachments and metadata records copied.
    pub messages: u64,
    pub attachments: u64,
    pub metadata: u64,
    /// Messages added.
    pub added: u64,
}

struct Copier<'a> {
    input: &'a Path,
    w: mcap::Writer<Cursor<Vec<u8>>>,
    /// Input schema / channel id -> output id (the writer numbers them itself and merges
    /// identical schemas, so the new channels' ids cannot collide with the input's).
    schemas: HashMap<u16, u16>,
    channels: HashMap<u16, u16>,
    new_ids: Vec<Option<(u16, u32)>>,
    counts: CopyCounts,
}

impl Copier<'_> {
    fn err(&self, what: impl std::fmt::Display) -> Error {
        Error::Data(format!("{}: {what}", self.input.display()))
    }

    fn add(&mut self, channels: &[NewChannel], m: &NewMessage) -> Result<()> {
        let c = &channels[m.channel];
        if self.new_ids[m.channel].is_none() {
            let schema_id = match &c.schema {
                Some((name, enc, data)) => self
                    .w
                    .add_schema(name, enc, data)
                    .map_err(|e| self.err(format!("schema {name}: {e}")))?,
                None => 0,
            };
            let id = self
                .w
                .add_channel(schema_id, c.topic, c.message_encoding, &BTreeMap::new())
                .map_err(|e| self.err(format!("channel {}: {e}", c.topic)))?;
            self.new_ids[m.channel] = Some((id, 0));
        }
        let (id, seq) = self.new_ids[m.channel].as_mut().expect("added above");
        *seq += 1;
        let header = MessageHeader {
            channel_id: *id,
            sequence: *seq,
            log_time: m.log_time,
            publish_time: m.log_time,
        };
        self.w
            .write_to_known_channel(&header, &m.data)
            .map_err(|e| Error::Data(format!("{} at log time {}: {e}", c.topic, m.log_time)))?;
        self.counts.added += 1;
        Ok(())
    }

    fn copy(&mut self, record: Record, channels: &[NewChannel]) -> Result<()> {
        match record {
            Record::Schema { header, data } => {
                let id = self
                    .w
                    .add_schema(&header.name, &header.encoding, &data)
                    .map_err(|e| self.err(format!("schema {}: {e}", header.name)))?;
                self.schemas.insert(header.id, id);
            }
            Record::Channel(c) => {
                if channels.iter().any(|n| n.topic == c.topic) {
                    return Err(self.err(format!(
                        "already has topic {} (a planned log?): plan the original",
                        c.topic
                    )));
                }
                let schema_id = match c.schema_id {
                    0 => 0,
                    s => *self.schemas.get(&s).ok_or_else(|| {
                        self.err(format!("channel {} names unknown schema {s}", c.topic))
                    })?,
                };
                let id = self
                    .w
                    .add_channel(schema_id, &c.topic, &c.message_encoding, &c.metadata)
                    .map_err(|e| self.err(format!("channel {}: {e}", c.topic)))?;
                self.channels.insert(c.id, id);
            }
            Record::Message { header, data } => {
                let t = header.log_time;
                let channel_id = *self.channels.get(&header.channel_id).ok_or_else(|| {
                    self.err(format!(
                        "message at log time {t} on unknown channel {}",
                        header.channel_id
                    ))
                })?;
                let h = MessageHeader {
                    channel_id,
                    ..header
                };
                self.w
                    .write_to_known_channel(&h, &data)
                    .map_err(|e| self.err(format!("message at log time {t}: {e}")))?;
                self.counts.messages += 1;
            }
            Record::Attachment { header, data, .. } => {
                let a = mcap::Attachment {
                    log_time: header.log_time,
                    create_time: header.create_time,
                    name: header.name,
                    media_type: header.media_type,
                    data,
                };
                self.w
                    .attach(&a)
                    .map_err(|e| self.err(format!("attachment {}: {e}", a.name)))?;
                self.counts.attachments += 1;
            }
            Record::Metadata(m) => {
                self.w
                    .write_metadata(&m)
                    .map_err(|e| self.err(format!("metadata {}: {e}", m.name)))?;
                self.counts.metadata += 1;
            }
            Record::Unknown { opcode, data } => {
                self.w
                    .write_private_record(opcode, &data, Default::default())
                    .map_err(|e| self.err(format!("record with opcode {opcode:#x}: {e}")))?;
            }
            // header, indexes, statistics: the writer writes its own
            _ => {}
        }
        Ok(())
    }
}

/// Write `out` (atomically): every schema, channel, message (with its sequence, log and
/// publish times and bytes), attachment, metadata and private record of the MCAP `bytes`
/// (read from `input`) in file order, plus `added`, each written before the first input
/// message later than it.
pub fn copy_with(
    input: &Path,
    bytes: &[u8],
    out: &Path,
    channels: &[NewChannel],
    added: &[NewMessage],
) -> Result<CopyCounts> {
    let bad = |e: mcap::McapError| Error::Data(format!("{}: {e}", input.display()));
    let mut records = mcap::read::ChunkFlattener::new_with_options(
        bytes,
        mcap::read::Options::ValidateChunkCrcs.into(),
    )
    .map_err(bad)?;
    let profile = match records.next() {
        Some(Ok(Record::Header(h))) => h.profile,
        Some(Err(e)) => return Err(bad(e)),
        _ => return Err(Error::Data(format!("{}: no MCAP header", input.display()))),
    };
    let w = mcap_options(&WriterOptions::default(), &profile)
        .create(Cursor::new(Vec::new()))
        .map_err(|e| Error::Data(format!("{}: {e}", out.display())))?;
    let mut c = Copier {
        input,
        w,
        schemas: HashMap::new(),
        channels: HashMap::new(),
        new_ids: vec![None; channels.len()],
        counts: CopyCounts::default(),
    };
    let mut order: Vec<&NewMessage> = added.iter().collect();
    order.sort_by_key(|m| m.log_time); // stable: same-time messages keep their order
    let mut next = order.into_iter().peekable();
    for r in records {
        let r = r.map_err(bad)?;
        if matches!(r, Record::DataEnd(_)) {
            break; // the summary follows: the writer writes its own
        }
        if let Record::Message { header, .. } = &r {
            while let Some(m) = next.next_if(|m| m.log_time < header.log_time) {
                c.add(channels, m)?;
            }
        }
        c.copy(r, channels)?;
    }
    for m in next {
        c.add(channels, m)?;
    }
    c.w.finish()
        .map_err(|e| Error::Data(format!("{}: finish: {e}", out.display())))?;
    let counts = c.counts.clone();
    crate::checkpoint::write_atomic(out, &c.w.into_inner().into_inner())?;
    Ok(counts)
}
