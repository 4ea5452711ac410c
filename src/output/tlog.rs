//! Telemetry log (`flight.tlog`) in the format MAVProxy writes and pymavlink reads.
//!
//! A tlog is a bare concatenation of records: an 8-byte big-endian count of microseconds since
//! the Unix epoch, then one raw MAVLink frame exactly as it crossed the link (v1 or v2, signed
//! or not). Both directions go into the one file, in the order they were seen, which is what
//! `mavlogdump.py`, MAVExplorer and `mavutil.mavlink_connection("flight.tlog")` expect. The
//! writer takes frames as bytes, so logging never re-encodes (and never alters) a message.
//! [`TlogReader`] splits a tlog back into records using only MAVLink's framing (start byte,
//! length, signed flag): enough to check a log without decoding a dialect.

use std::fs::File;
use std::io::{self, BufWriter, Read, Write};
use std::path::Path;
use std::time::{SystemTime, UNIX_EPOCH};

/// MAVLink 1 start-of-frame byte.
const STX_V1: u8 = 0xFE;
/// MAVLink 2 start-of-frame byte.
const STX_V2: u8 = 0xFD;
/// MAVLink 1 header: STX, len, seq, sysid, compid, msgid.
const HEADER_V1: usize = 6;
/// MAVLink 2 header: STX, len, incompat, compat, seq, sysid, compid, msgid (3 bytes).
const HEADER_V2: usize = 10;
/// CRC after the payload.
const CRC_LEN: usize = 2;
/// MAVLink 2 signature appended when `incompat_flags` has bit 0 set.
const SIGNATURE_LEN: usize = 13;
/// `incompat_flags` bit that marks a signed MAVLink 2 frame.
const IFLAG_SIGNED: u8 = 0x01;

/// Microseconds since the Unix epoch of `t` (0 before the epoch): the tlog timestamp.
pub fn unix_us(t: SystemTime) -> u64 {
    t.duration_since(UNIX_EPOCH)
        .map(|d| u64::try_from(d.as_micros()).unwrap_or(u64::MAX))
        .unwrap_or(0)
}

/// Buffered tlog writer; call [`TlogWriter::flush`] at the end (dropping it flushes too, but
/// silently ignores an error).
#[derive(Debug)]
pub struct TlogWriter<W: Write = BufWriter<File>> {
    /// Destination; buffered so that a 50 Hz telemetry stream does not cost a syscall per frame.
    out: W,
}

impl TlogWriter<BufWriter<File>> {
    /// Creates (or truncates) the tlog at `path`.
    pub fn create(path: impl AsRef<Path>) -> io::Result<Self> {
        Ok(Self::from_writer(BufWriter::new(File::create(path)?)))
    }
}

impl<W: Write> TlogWriter<W> {
    /// Writes tlog records into any writer (a `Vec<u8>` in tests).
    pub fn from_writer(out: W) -> Self {
        Self { out }
    }

    /// Appends one record: `unix_us` big-endian, then `frame` verbatim.
    pub fn write_frame(&mut self, unix_us: u64, frame: &[u8]) -> io::Result<()> {
        self.out.write_all(&unix_us.to_be_bytes())?;
        self.out.write_all(frame)
    }

    /// Pushes buffered records to the file.
    pub fn flush(&mut self) -> io::Result<()> {
        self.out.flush()
    }

    /// The underlying writer (unflushed data stays in it when it is a `BufWriter`).
    pub fn into_inner(self) -> W {
        self.out
    }
}

/// Why a tlog could not be split into records.
#[derive(Debug, thiserror::Error)]
pub enum TlogError {
    /// Reading the underlying file failed.
    #[error("reading tlog: {0}")]
    Io(#[from] io::Error),
    /// A record did not start with a MAVLink start byte after its timestamp.
    #[error("byte {offset}: expected a MAVLink start byte (0xFD or 0xFE), found {byte:#04x}")]
    BadStart {
        /// File offset of the offending byte.
        offset: u64,
        /// The byte found there.
        byte: u8,
    },
    /// The file ended inside a record.
    #[error("byte {offset}: tlog ends inside a record")]
    Truncated {
        /// File offset of the record that was cut short.
        offset: u64,
    },
}

/// One tlog record.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TlogRecord {
    /// When the frame was logged, microseconds since the Unix epoch.
    pub unix_us: u64,
    /// The MAVLink frame, start byte to CRC (and signature when signed).
    pub frame: Vec<u8>,
}

/// Iterator over the records of a tlog; stops after the first error.
#[derive(Debug)]
pub struct TlogReader<R: Read> {
    /// Source of tlog bytes.
    input: R,
    /// Bytes consumed so far, for error messages.
    offset: u64,
    /// Set after an error or the end, so the iterator is fused.
    done: bool,
}

impl TlogReader<io::BufReader<File>> {
    /// Opens the tlog at `path`.
    pub fn open(path: impl AsRef<Path>) -> io::Result<Self> {
        Ok(Self::new(io::BufReader::new(File::open(path)?)))
    }
}

impl<R: Read> TlogReader<R> {
    /// Reads records from `input`.
    pub fn new(input: R) -> Self {
        Self {
            input,
            offset: 0,
            done: false,
        }
    }

    /// Fills `buf`, returning false on a clean end of input before its first byte.
    fn fill(&mut self, buf: &mut [u8], record_start: u64, eof_ok: bool) -> Result<bool, TlogError> {
        let mut got = 0;
        while got < buf.len() {
            match self.input.read(&mut buf[got..]) {
                Ok(0) if got == 0 && eof_ok => return Ok(false),
                Ok(0) => {
                    return Err(TlogError::Truncated {
                        offset: record_start,
                    })
                }
                Ok(n) => got += n,
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(e) => return Err(e.into()),
            }
        }
        self.offset += buf.len() as u64;
        Ok(true)
    }

    fn next_record(&mut self) -> Result<Option<TlogRecord>, TlogError> {
        let start = self.offset;
        let mut ts = [0u8; 8];
        if !self.fill(&mut ts, start, true)? {
            return Ok(None);
        }
        let mut head = [0u8; 2];
        self.fill(&mut head, start, false)?;
        let (stx, len) = (head[0], usize::from(head[1]));
        let mut frame = head.to_vec();
        match stx {
            STX_V1 => {
                frame.resize(HEADER_V1 + len + CRC_LEN, 0);
                self.fill(&mut frame[2..], start, false)?;
            }
            STX_V2 => {
                frame.resize(HEADER_V2, 0);
                self.fill(&mut frame[2..], start, false)?;
                let signed = frame[2] & IFLAG_SIGNED != 0;
                let rest = len + CRC_LEN + if signed { SIGNATURE_LEN } else { 0 };
                frame.resize(HEADER_V2 + rest, 0);
                self.fill(&mut frame[HEADER_V2..], start, false)?;
            }
            byte => {
                return Err(TlogError::BadStart {
                    offset: start + 8,
                    byte,
                })
            }
        }
        Ok(Some(TlogRecord {
            unix_us: u64::from_be_bytes(ts),
            frame,
        }))
    }
}

impl<R: Read> Iterator for TlogReader<R> {
    type Item = Result<TlogRecord, TlogError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.done {
            return None;
        }
        match self.next_record() {
            Ok(Some(r)) => Some(Ok(r)),
            Ok(None) => {
                self.done = true;
                None
            }
            Err(e) => {
                self.done = true;
                Some(Err(e))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::ardupilotmega::{
        MavAutopilot, MavCmd, MavMessage, MavModeFlag, MavState, MavType, COMMAND_LONG_DATA,
        HEARTBEAT_DATA,
    };
    use mavlink::MavHeader;

    fn heartbeat() -> MavMessage {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 15,
            mavtype: MavType::MAV_TYPE_FIXED_WING,
            autopilot: MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
            base_mode: MavModeFlag::from_bits_truncate(217),
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        })
    }

    fn gripper_release() -> MavMessage {
        MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            param1: 1.0,
            param2: 0.0,
            command: MavCmd::MAV_CMD_DO_GRIPPER,
            target_system: 1,
            target_component: 1,
            ..Default::default()
        })
    }

    fn frame_v2(sys: u8, seq: u8, msg: &MavMessage) -> Vec<u8> {
        let mut buf = Vec::new();
        let header = MavHeader {
            system_id: sys.into(),
            component_id: 1,
            sequence: seq,
        };
        mavlink::write_v2_msg(&mut buf, header, msg).expect("writing to a Vec cannot fail");
        buf
    }

    #[test]
    fn tlog_round_trip_of_mavlink_frames() {
        let frames = [
            (1_700_000_000_000_000u64, frame_v2(1, 0, &heartbeat())),
            (1_700_000_000_020_000, frame_v2(255, 7, &gripper_release())),
            (1_700_000_000_040_000, frame_v2(1, 1, &heartbeat())),
        ];
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("flight.tlog");
        let mut w = TlogWriter::create(&path).expect("create");
        for (t, f) in &frames {
            w.write_frame(*t, f).expect("write");
        }
        w.flush().expect("flush");
        drop(w);

        let bytes = std::fs::read(&path).expect("read back");
        let want: usize = frames.iter().map(|(_, f)| 8 + f.len()).sum();
        assert_eq!(bytes.len(), want);
        assert_eq!(&bytes[..8], &frames[0].0.to_be_bytes());
        assert_eq!(bytes[8], STX_V2);

        let records: Vec<TlogRecord> = TlogReader::open(&path)
            .expect("open")
            .collect::<Result<_, _>>()
            .expect("parse");
        assert_eq!(records.len(), frames.len());
        for (r, (t, f)) in records.iter().zip(&frames) {
            assert_eq!(r.unix_us, *t);
            assert_eq!(&r.frame, f);
        }
        // The frames decode back to the messages through the mavlink crate.
        let mut reader = mavlink::MavlinkReader::new(&records[1].frame[..]);
        let (h, msg) = reader
            .read_any_message::<MavMessage>()
            .expect("decode COMMAND_LONG");
        assert_eq!(h.system_id, 255);
        assert_eq!(msg, gripper_release());
    }

    #[test]
    fn tlog_reader_handles_v1_and_signed_v2() {
        let mut v1 = Vec::new();
        mavlink::write_v1_msg(&mut v1, MavHeader::default(), &heartbeat()).expect("v1");
        let mut signed = frame_v2(1, 3, &heartbeat());
        // Mark it signed and append a (dummy) 13-byte signature: framing is all we check.
        signed[2] |= IFLAG_SIGNED;
        signed.extend_from_slice(&[0xAB; SIGNATURE_LEN]);
        let mut w = TlogWriter::from_writer(Vec::new());
        w.write_frame(1, &v1).expect("write");
        w.write_frame(2, &signed).expect("write");
        w.write_frame(3, &frame_v2(1, 4, &heartbeat()))
            .expect("write");
        let bytes = w.into_inner();
        let recs: Vec<TlogRecord> = TlogReader::new(&bytes[..])
            .collect::<Result<_, _>>()
            .expect("parse");
        assert_eq!(recs.len(), 3);
        assert_eq!(recs[0].frame, v1);
        assert_eq!(recs[1].frame, signed);
        assert_eq!(recs[2].unix_us, 3);
    }

    #[test]
    fn tlog_reader_reports_truncation_and_garbage() {
        let f = frame_v2(1, 0, &heartbeat());
        let mut w = TlogWriter::from_writer(Vec::new());
        w.write_frame(5, &f).expect("write");
        let mut bytes = w.into_inner();
        let cut = &bytes[..bytes.len() - 1];
        let mut r = TlogReader::new(cut);
        assert!(matches!(
            r.next(),
            Some(Err(TlogError::Truncated { offset: 0 }))
        ));
        assert!(r.next().is_none());

        bytes[8] = 0x42;
        let mut r = TlogReader::new(&bytes[..]);
        assert!(matches!(
            r.next(),
            Some(Err(TlogError::BadStart {
                offset: 8,
                byte: 0x42
            }))
        ));
    }

    #[test]
    fn unix_us_of_known_instant() {
        let t = UNIX_EPOCH + std::time::Duration::from_micros(1_234_567);
        assert_eq!(unix_us(t), 1_234_567);
        assert_eq!(unix_us(UNIX_EPOCH - std::time::Duration::from_secs(1)), 0);
    }
}
