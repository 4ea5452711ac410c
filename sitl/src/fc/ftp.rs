//! MAVLink FTP (FILE_TRANSFER_PROTOCOL, message 110) as far as a vehicle without files
//! answers it: at once, so that a GCS falls back without waiting. MAVProxy's `param fetch`
//! and QGroundControl first try to read `@PARAM/param.pck` by FTP and fall back to
//! PARAM_REQUEST_LIST only when that fails; with no answer they wait out two time-outs.
//! ArduPilot's and PX4's FTP servers answer every request with an ACK or a NAK carrying an
//! error code; this one has no file system: session resets are ACKed, opening, listing or
//! changing a path is NAKed FileNotFound, a read or write in a session InvalidSession, and an
//! unknown opcode UnknownCommand. Pure: the payload in, the answer's payload out.

/// Payload bytes of FILE_TRANSFER_PROTOCOL.
pub const PAYLOAD_LEN: usize = 251;

/// Opcodes (MAVLink FTP).
pub mod op {
    /// Terminate a session.
    pub const TERMINATE_SESSION: u8 = 1;
    /// Reset all sessions.
    pub const RESET_SESSIONS: u8 = 2;
    /// List a directory.
    pub const LIST_DIRECTORY: u8 = 3;
    /// Open a file for reading.
    pub const OPEN_FILE_RO: u8 = 4;
    /// Read from a session.
    pub const READ_FILE: u8 = 5;
    /// Create a file.
    pub const CREATE_FILE: u8 = 6;
    /// Write in a session.
    pub const WRITE_FILE: u8 = 7;
    /// Remove a file.
    pub const REMOVE_FILE: u8 = 8;
    /// Create a directory.
    pub const CREATE_DIRECTORY: u8 = 9;
    /// Remove a directory.
    pub const REMOVE_DIRECTORY: u8 = 10;
    /// Open a file for writing.
    pub const OPEN_FILE_WO: u8 = 11;
    /// Truncate a file.
    pub const TRUNCATE_FILE: u8 = 12;
    /// Rename.
    pub const RENAME: u8 = 13;
    /// CRC32 of a file.
    pub const CALC_FILE_CRC32: u8 = 14;
    /// Burst read from a session.
    pub const BURST_READ_FILE: u8 = 15;
    /// An answer: success.
    pub const ACK: u8 = 128;
    /// An answer: failure, the error code in data[0].
    pub const NAK: u8 = 129;
}

/// NAK error codes (MAVLink FTP).
pub mod err {
    /// The session is not open.
    pub const INVALID_SESSION: u8 = 4;
    /// The opcode is not known.
    pub const UNKNOWN_COMMAND: u8 = 7;
    /// No such file or directory.
    pub const FILE_NOT_FOUND: u8 = 10;
}

/// The answer to the FTP request `payload`, or None for a payload that is itself an answer
/// (ACK / NAK from a GCS: nothing to say). Header: seq (u16 LE, the request's + 1), session,
/// opcode (ACK / NAK), size (0, or 1: the error code), req_opcode, burst_complete 0, padding,
/// offset 0.
pub fn reply(payload: &[u8; PAYLOAD_LEN]) -> Option<[u8; PAYLOAD_LEN]> {
    let seq = u16::from_le_bytes([payload[0], payload[1]]);
    let (session, opcode) = (payload[2], payload[3]);
    let nak = match opcode {
        op::ACK | op::NAK => return None,
        op::TERMINATE_SESSION | op::RESET_SESSIONS => None,
        op::LIST_DIRECTORY
        | op::OPEN_FILE_RO
        | op::CREATE_FILE
        | op::REMOVE_FILE
        | op::CREATE_DIRECTORY
        | op::REMOVE_DIRECTORY
        | op::OPEN_FILE_WO
        | op::TRUNCATE_FILE
        | op::RENAME
        | op::CALC_FILE_CRC32 => Some(err::FILE_NOT_FOUND),
        op::READ_FILE | op::WRITE_FILE | op::BURST_READ_FILE => Some(err::INVALID_SESSION),
        _ => Some(err::UNKNOWN_COMMAND),
    };
    let mut out = [0u8; PAYLOAD_LEN];
    out[..2].copy_from_slice(&seq.wrapping_add(1).to_le_bytes());
    out[2] = session;
    out[5] = opcode;
    match nak {
        None => out[3] = op::ACK,
        Some(code) => {
            out[3] = op::NAK;
            out[4] = 1;
            out[12] = code;
        }
    }
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn request(seq: u16, session: u8, opcode: u8, path: &str) -> [u8; PAYLOAD_LEN] {
        let mut p = [0u8; PAYLOAD_LEN];
        p[..2].copy_from_slice(&seq.to_le_bytes());
        p[2] = session;
        p[3] = opcode;
        p[4] = path.len() as u8;
        p[12..12 + path.len()].copy_from_slice(path.as_bytes());
        p
    }

    #[test]
    fn opening_param_pck_is_refused_at_once_with_file_not_found() {
        // MAVProxy's `param fetch`: OpenFileRO "@PARAM/param.pck", seq 7, session 0.
        let r = reply(&request(7, 0, op::OPEN_FILE_RO, "@PARAM/param.pck")).expect("answer");
        assert_eq!(u16::from_le_bytes([r[0], r[1]]), 8, "seq + 1");
        assert_eq!((r[2], r[3], r[4], r[5]), (0, op::NAK, 1, op::OPEN_FILE_RO));
        assert_eq!(r[12], err::FILE_NOT_FOUND);
        assert!(r[13..].iter().all(|&b| b == 0) && r[6..12].iter().all(|&b| b == 0));
    }

    #[test]
    fn resets_are_acked_session_ops_and_unknown_opcodes_are_naked_and_answers_ignored() {
        let r = reply(&request(65535, 3, op::RESET_SESSIONS, "")).expect("answer");
        assert_eq!(u16::from_le_bytes([r[0], r[1]]), 0, "seq wraps");
        assert_eq!(
            (r[2], r[3], r[4], r[5]),
            (3, op::ACK, 0, op::RESET_SESSIONS)
        );
        let r = reply(&request(1, 2, op::TERMINATE_SESSION, "")).expect("answer");
        assert_eq!((r[3], r[4]), (op::ACK, 0));
        for o in [op::READ_FILE, op::WRITE_FILE, op::BURST_READ_FILE] {
            let r = reply(&request(1, 2, o, "")).expect("answer");
            assert_eq!((r[3], r[5], r[12]), (op::NAK, o, err::INVALID_SESSION));
        }
        for o in [
            op::LIST_DIRECTORY,
            op::CALC_FILE_CRC32,
            op::RENAME,
            op::CREATE_FILE,
        ] {
            let r = reply(&request(1, 0, o, "/")).expect("answer");
            assert_eq!((r[3], r[12]), (op::NAK, err::FILE_NOT_FOUND));
        }
        for o in [0u8, 16, 127, 200] {
            let r = reply(&request(1, 0, o, "")).expect("answer");
            assert_eq!((r[3], r[5], r[12]), (op::NAK, o, err::UNKNOWN_COMMAND));
        }
        assert_eq!(reply(&request(1, 0, op::ACK, "")), None);
        assert_eq!(reply(&request(1, 0, op::NAK, "")), None);
    }
}
