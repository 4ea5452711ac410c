//! Raw MAVLink frames the typed dialect cannot hold.
//!
//! The `mavlink` crate decodes a COMMAND_LONG / COMMAND_INT into a `MavCmd` enum, so a command
//! id outside the dialect (31999, a vendor's private command) fails to parse and would go
//! unanswered. ArduPilot answers every command it does not implement with COMMAND_ACK
//! UNSUPPORTED, so a GCS's retries stop. This module reads frames raw (CRC and signature
//! checked by the crate), decodes them into the typed message when it can, and otherwise
//! recognises an unknown command and writes its COMMAND_ACK by hand.

use mavlink::dialects::ardupilotmega::{MavCmd, MavMessage, MavResult, COMMAND_ACK_DATA};
use mavlink::{MAVLinkMessageRaw, MAVLinkV2MessageRaw, MavHeader, Message, SigningData};

/// COMMAND_LONG's message id.
const COMMAND_LONG_ID: u32 = 76;
/// COMMAND_INT's message id.
const COMMAND_INT_ID: u32 = 75;
/// COMMAND_ACK's CRC_EXTRA byte (common.xml).
const COMMAND_ACK_CRC_EXTRA: u8 = 143;
/// Offset of the payload in an unsigned-header MAVLink 2 frame (STX + 9 header bytes).
const V2_PAYLOAD_OFFSET: usize = 10;

/// A command the dialect does not know, as it arrived.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct UnknownCommand {
    /// The command id.
    pub command: u16,
    /// (target_system, target_component) of the request.
    pub target: (u8, u8),
}

/// What one raw frame holds.
#[derive(Debug)]
pub enum Decoded {
    /// A message of the dialect.
    Msg(MavHeader, Box<MavMessage>),
    /// A COMMAND_LONG / COMMAND_INT with a command id outside the dialect.
    UnknownCommand(MavHeader, UnknownCommand),
    /// A valid frame that does not decode otherwise (skipped, as ArduPilot does).
    Skip,
}

/// The header of a raw frame.
pub fn header(raw: &MAVLinkMessageRaw) -> MavHeader {
    MavHeader {
        system_id: raw.system_id(),
        component_id: raw.component_id(),
        sequence: raw.sequence(),
    }
}

/// Decodes a raw frame (already framed and CRC-checked by the `mavlink` crate).
pub fn decode(raw: &MAVLinkMessageRaw) -> Decoded {
    let h = header(raw);
    let id = raw.message_id();
    match MavMessage::parse(raw.version(), id, raw.payload()) {
        Ok(m) => Decoded::Msg(h, Box::new(m)),
        Err(_) => match unknown_command(id, raw.payload()) {
            Some(c) => Decoded::UnknownCommand(h, c),
            None => Decoded::Skip,
        },
    }
}

/// The command id and target of a COMMAND_LONG / COMMAND_INT payload (MAVLink 2 trims
/// trailing zero bytes, so a short payload reads as zeros).
pub fn unknown_command(msg_id: u32, payload: &[u8]) -> Option<UnknownCommand> {
    // Wire order: COMMAND_LONG = 7 floats (28 bytes), command u16, target_system,
    // target_component, confirmation; COMMAND_INT = 4 floats, x, y (i32), z (f32) = 28 bytes,
    // command u16, target_system, target_component, frame, current, autocontinue.
    if msg_id != COMMAND_LONG_ID && msg_id != COMMAND_INT_ID {
        return None;
    }
    let byte = |i: usize| payload.get(i).copied().unwrap_or(0);
    let command = u16::from_le_bytes([byte(28), byte(29)]);
    // A command the dialect knows failed for another reason (a bad enum in another field):
    // not ours to answer as unknown.
    let known: Option<MavCmd> = num_traits::FromPrimitive::from_u16(command);
    if known.is_some() {
        return None;
    }
    Some(UnknownCommand {
        command,
        target: (byte(30), byte(31)),
    })
}

/// A MAVLink 2 COMMAND_ACK frame for a command id the dialect cannot hold: `result` for
/// `command`, addressed to `to` (sysid, compid), signed with `signing` when given.
pub fn command_ack_frame(
    header: MavHeader,
    command: u16,
    result: MavResult,
    to: (u8, u8),
    signing: Option<&SigningData>,
) -> Vec<u8> {
    // Serialise with a placeholder command of the dialect, then put the real id in its place
    // (the first field on the wire) and recompute the CRC (and the signature).
    let ack = MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
        command: MavCmd::MAV_CMD_USER_1,
        result,
        target_system: to.0,
        target_component: to.1,
        ..Default::default()
    });
    let header = MavHeader {
        system_id: header.system_id.min(u8::MAX as u32),
        ..header
    };
    let signed = signing.is_some();
    let mut raw = MAVLinkV2MessageRaw::new();
    if signed {
        raw.serialize_message_for_signing(header, &ack);
    } else {
        raw.serialize_message(header, &ack);
    }
    let len = raw.payload_length() as usize;
    {
        let b = raw.as_mut_slice();
        b[V2_PAYLOAD_OFFSET..V2_PAYLOAD_OFFSET + 2].copy_from_slice(&command.to_le_bytes());
        let crc = mavlink::calculate_crc(&b[1..V2_PAYLOAD_OFFSET + len], COMMAND_ACK_CRC_EXTRA);
        b[V2_PAYLOAD_OFFSET + len..V2_PAYLOAD_OFFSET + len + 2].copy_from_slice(&crc.to_le_bytes());
    }
    if let (true, Some(s)) = (signed, signing) {
        s.sign_message(&mut raw);
    }
    raw.raw_bytes().to_vec()
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::ardupilotmega::COMMAND_LONG_DATA;

    /// A COMMAND_LONG frame for `command` written by the crate, its id patched in by hand.
    fn command_long_frame(command: u16) -> Vec<u8> {
        let m = MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            param1: 1.0,
            command: MavCmd::MAV_CMD_USER_1,
            target_system: 1,
            target_component: 1,
            ..Default::default()
        });
        let mut raw = MAVLinkV2MessageRaw::new();
        let h = MavHeader {
            system_id: 255,
            component_id: 190,
            sequence: 3,
        };
        raw.serialize_message(h, &m);
        let len = raw.payload_length() as usize;
        let b = raw.as_mut_slice();
        b[V2_PAYLOAD_OFFSET + 28..V2_PAYLOAD_OFFSET + 30].copy_from_slice(&command.to_le_bytes());
        // COMMAND_LONG's CRC_EXTRA is 152 (common.xml).
        let crc = mavlink::calculate_crc(&b[1..V2_PAYLOAD_OFFSET + len], 152);
        b[V2_PAYLOAD_OFFSET + len..V2_PAYLOAD_OFFSET + len + 2].copy_from_slice(&crc.to_le_bytes());
        raw.raw_bytes().to_vec()
    }

    #[test]
    fn an_unknown_command_is_recognised_and_a_known_one_parses() {
        let f = command_long_frame(31999);
        let mut r = mavlink::MavlinkReader::new(&f[..]);
        let raw = r
            .read_any_raw_message_signed::<MavMessage>(None)
            .expect("valid frame");
        match decode(&raw) {
            Decoded::UnknownCommand(h, c) => {
                assert_eq!((h.system_id, h.component_id), (255, 190));
                assert_eq!(
                    c,
                    UnknownCommand {
                        command: 31999,
                        target: (1, 1)
                    }
                );
            }
            other => panic!("{other:?}"),
        }
        // 400 = MAV_CMD_COMPONENT_ARM_DISARM decodes as a typed message.
        let f = command_long_frame(400);
        let mut r = mavlink::MavlinkReader::new(&f[..]);
        let raw = r.read_any_raw_message_signed::<MavMessage>(None).unwrap();
        assert!(
            matches!(decode(&raw), Decoded::Msg(_, m) if matches!(*m, MavMessage::COMMAND_LONG(_)))
        );
    }

    #[test]
    fn the_hand_written_ack_is_a_valid_frame_with_the_unknown_id() {
        let h = MavHeader {
            system_id: 1,
            component_id: 1,
            sequence: 9,
        };
        let f = command_ack_frame(
            h,
            31999,
            MavResult::MAV_RESULT_UNSUPPORTED,
            (255, 190),
            None,
        );
        let mut r = mavlink::MavlinkReader::new(&f[..]);
        let raw = r
            .read_any_raw_message_signed::<MavMessage>(None)
            .expect("CRC valid");
        assert_eq!(raw.message_id(), 77);
        let p = raw.payload();
        assert_eq!(u16::from_le_bytes([p[0], p[1]]), 31999);
        assert_eq!(p[2], MavResult::MAV_RESULT_UNSUPPORTED as u8);
        // Signed: the signature verifies with the same key.
        let key = [5u8; 32];
        let sd = SigningData::from_config(mavlink::SigningConfig::new(key, 0, true, false));
        let f = command_ack_frame(
            h,
            31999,
            MavResult::MAV_RESULT_UNSUPPORTED,
            (255, 190),
            Some(&sd),
        );
        let check = SigningData::from_config(mavlink::SigningConfig::new(key, 0, true, false));
        let mut r = mavlink::MavlinkReader::new(&f[..]);
        let raw = r
            .read_any_raw_message_signed::<MavMessage>(Some(&check))
            .expect("signature valid");
        assert_eq!(
            u16::from_le_bytes([raw.payload()[0], raw.payload()[1]]),
            31999
        );
    }
}
