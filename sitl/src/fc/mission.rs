//! The MAVLink mission protocol, vehicle side, for the MISSION, FENCE and RALLY item lists.
//!
//! Download: MISSION_REQUEST_LIST -> MISSION_COUNT; each MISSION_REQUEST_INT is answered with
//! MISSION_ITEM_INT and each legacy MISSION_REQUEST with MISSION_ITEM (lat/lon as float
//! degrees); a sequence number out of range gets MISSION_ACK INVALID_SEQUENCE. Downloads hold
//! no state, so any number of GCSs may download at once.
//!
//! Upload: MISSION_COUNT (or MISSION_WRITE_PARTIAL_LIST for a range of existing items) starts a
//! transfer; the vehicle asks for each item in turn, with MISSION_REQUEST_INT, except that it
//! uses the legacy MISSION_REQUEST (id 40) for FENCE uploads (as ArduPlane was measured to do)
//! and for the rest of any transfer in which the GCS answered with a legacy MISSION_ITEM. A GCS
//! must answer either request with either item message. Duplicates and out-of-order items are
//! tolerated (the expected item is asked for again); a request unanswered for
//! [`RETRY_MS`] of vehicle time is repeated, and after [`MAX_RETRIES`] repeats the transfer is
//! abandoned with MISSION_ACK OPERATION_CANCELLED, so a GCS that vanishes stalls nothing. A
//! new MISSION_COUNT from anyone restarts the transfer. On the last item the list is replaced
//! atomically and MISSION_ACK ACCEPTED sent; if that ack is lost and the GCS re-sends the last
//! item, the ack is repeated. Items are stored exactly as received (legacy MISSION_ITEMs are
//! converted once to MISSION_ITEM_INT units) and served back verbatim.
//!
//! As in ArduPilot, MISSION seq 0 is home: clearing the mission (or uploading zero items) keeps
//! a one-item list holding home.

// ArduPlane still speaks the superseded messages (SET_MODE, REQUEST_DATA_STREAM, MISSION_ITEM,
// MISSION_REQUEST, ...) and GCSs still send them, so this vehicle must too.
#![allow(deprecated)]

use super::{Dest, Outgoing};
use mavlink::dialects::ardupilotmega::{
    MavCmd, MavFrame, MavMessage, MavMissionResult, MavMissionType, MISSION_ACK_DATA,
    MISSION_COUNT_DATA, MISSION_ITEM_DATA, MISSION_ITEM_INT_DATA, MISSION_REQUEST_DATA,
    MISSION_REQUEST_INT_DATA,
};
use mavlink::MavHeader;

/// A request unanswered this long (vehicle time) is repeated, ms.
pub const RETRY_MS: u64 = 1000;
/// Repeats before an upload is abandoned.
pub const MAX_RETRIES: u32 = 5;
/// Largest list accepted (MISSION_ACK NO_SPACE above).
pub const MAX_ITEMS: u16 = 2000;

/// Index of a mission type's list.
fn slot(ty: MavMissionType) -> Option<usize> {
    match ty {
        MavMissionType::MAV_MISSION_TYPE_MISSION => Some(0),
        MavMissionType::MAV_MISSION_TYPE_FENCE => Some(1),
        MavMissionType::MAV_MISSION_TYPE_RALLY => Some(2),
        _ => None,
    }
}

/// True for frames whose x/y are latitude/longitude.
pub fn is_global(frame: MavFrame) -> bool {
    matches!(
        frame,
        MavFrame::MAV_FRAME_GLOBAL
            | MavFrame::MAV_FRAME_GLOBAL_INT
            | MavFrame::MAV_FRAME_GLOBAL_RELATIVE_ALT
            | MavFrame::MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
            | MavFrame::MAV_FRAME_GLOBAL_TERRAIN_ALT
            | MavFrame::MAV_FRAME_GLOBAL_TERRAIN_ALT_INT
    )
}

/// A legacy item in MISSION_ITEM_INT units (degE7 for global frames, 1e4 m otherwise).
pub fn item_to_int(i: &MISSION_ITEM_DATA) -> MISSION_ITEM_INT_DATA {
    let scale = if is_global(i.frame) { 1e7 } else { 1e4 };
    let conv = |v: f32| {
        let s = (v as f64 * scale).round();
        if s.is_finite() {
            s.clamp(i32::MIN as f64, i32::MAX as f64) as i32
        } else {
            0
        }
    };
    MISSION_ITEM_INT_DATA {
        param1: i.param1,
        param2: i.param2,
        param3: i.param3,
        param4: i.param4,
        x: conv(i.x),
        y: conv(i.y),
        z: i.z,
        seq: i.seq,
        command: i.command,
        target_system: i.target_system,
        target_component: i.target_component,
        frame: i.frame,
        current: i.current,
        autocontinue: i.autocontinue,
        mission_type: i.mission_type,
    }
}

/// A stored item as a legacy MISSION_ITEM (float degrees).
pub fn int_to_item(i: &MISSION_ITEM_INT_DATA) -> MISSION_ITEM_DATA {
    let scale = if is_global(i.frame) { 1e-7 } else { 1e-4 };
    MISSION_ITEM_DATA {
        param1: i.param1,
        param2: i.param2,
        param3: i.param3,
        param4: i.param4,
        x: (i.x as f64 * scale) as f32,
        y: (i.y as f64 * scale) as f32,
        z: i.z,
        seq: i.seq,
        command: i.command,
        target_system: i.target_system,
        target_component: i.target_component,
        frame: i.frame,
        current: i.current,
        autocontinue: i.autocontinue,
        mission_type: i.mission_type,
    }
}

/// An upload in progress.
#[derive(Debug, Clone)]
struct Upload {
    /// Which list is being written.
    ty: MavMissionType,
    /// First sequence number of the transfer (0, or the partial list's start).
    start: u16,
    /// One past the last sequence number expected.
    end: u16,
    /// Next sequence number wanted.
    next: u16,
    /// Items received so far (for seq start..next).
    items: Vec<MISSION_ITEM_INT_DATA>,
    /// Ask with the legacy MISSION_REQUEST.
    legacy: bool,
    /// The GCS doing the upload (requests and acks go back to it).
    gcs: (u32, u8),
    /// Vehicle time of the last request sent, ms.
    last_ms: u64,
    /// Repeats of the current request so far.
    retries: u32,
}

/// What a message did to the stored lists.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Change {
    /// Nothing stored changed.
    None,
    /// This list was replaced or cleared.
    Replaced(MavMissionType),
}

/// The three item lists and the upload state machine.
#[derive(Debug, Clone)]
pub struct MissionProtocol {
    /// MISSION, FENCE, RALLY items exactly as served.
    lists: [Vec<MISSION_ITEM_INT_DATA>; 3],
    /// The upload in progress, if any.
    upload: Option<Upload>,
    /// (type, last seq, gcs) of the last completed upload, to repeat a lost final ack.
    last_done: Option<(MavMissionType, u16, (u32, u8))>,
    /// The home item kept at MISSION seq 0 after a clear.
    home: MISSION_ITEM_INT_DATA,
}

fn ack(gcs: (u32, u8), ty: MavMissionType, result: MavMissionResult) -> MavMessage {
    MavMessage::MISSION_ACK(MISSION_ACK_DATA {
        target_system: gcs.0 as u8,
        target_component: gcs.1,
        mavtype: result,
        mission_type: ty,
        opaque_id: 0,
    })
}

impl MissionProtocol {
    /// Serves `mission` and `fence` (home must be `mission[0]`).
    pub fn new(mission: Vec<MISSION_ITEM_INT_DATA>, fence: Vec<MISSION_ITEM_INT_DATA>) -> Self {
        let home = mission.first().cloned().unwrap_or(MISSION_ITEM_INT_DATA {
            command: MavCmd::MAV_CMD_NAV_WAYPOINT,
            ..Default::default()
        });
        Self {
            lists: [mission, fence, Vec::new()],
            upload: None,
            last_done: None,
            home,
        }
    }

    /// Replaces the served lists (an episode reset); abandons any upload.
    pub fn replace(
        &mut self,
        mission: Vec<MISSION_ITEM_INT_DATA>,
        fence: Vec<MISSION_ITEM_INT_DATA>,
    ) {
        *self = Self::new(mission, fence);
    }

    /// The items of `ty` (empty for unknown types).
    pub fn items(&self, ty: MavMissionType) -> &[MISSION_ITEM_INT_DATA] {
        match slot(ty) {
            Some(i) => &self.lists[i],
            None => &[],
        }
    }

    /// True while an upload is in progress.
    pub fn uploading(&self) -> bool {
        self.upload.is_some()
    }

    fn request(&self, u: &Upload) -> MavMessage {
        if u.legacy {
            MavMessage::MISSION_REQUEST(MISSION_REQUEST_DATA {
                seq: u.next,
                target_system: u.gcs.0 as u8,
                target_component: u.gcs.1,
                mission_type: u.ty,
            })
        } else {
            MavMessage::MISSION_REQUEST_INT(MISSION_REQUEST_INT_DATA {
                seq: u.next,
                target_system: u.gcs.0 as u8,
                target_component: u.gcs.1,
                mission_type: u.ty,
            })
        }
    }

    fn begin(
        &mut self,
        gcs: (u32, u8),
        ty: MavMissionType,
        start: u16,
        end: u16,
        now_ms: u64,
        out: &mut Vec<Outgoing>,
    ) {
        let u = Upload {
            ty,
            start,
            end,
            next: start,
            items: Vec::with_capacity((end - start) as usize),
            legacy: ty == MavMissionType::MAV_MISSION_TYPE_FENCE,
            gcs,
            last_ms: now_ms,
            retries: 0,
        };
        out.push(Outgoing {
            msg: self.request(&u),
            to: Dest::Reply,
        });
        self.upload = Some(u);
    }

    /// Answers a download request for item `seq` of `ty`: MISSION_ITEM_INT, or the legacy
    /// MISSION_ITEM when the GCS asked with MISSION_REQUEST; INVALID_SEQUENCE past the end.
    fn serve_item(
        &self,
        gcs: (u32, u8),
        ty: MavMissionType,
        seq: u16,
        legacy: bool,
        out: &mut Vec<Outgoing>,
    ) {
        match self.items(ty).get(seq as usize) {
            Some(it) => {
                let mut it = it.clone();
                it.target_system = gcs.0 as u8;
                it.target_component = gcs.1;
                let msg = if legacy {
                    MavMessage::MISSION_ITEM(int_to_item(&it))
                } else {
                    MavMessage::MISSION_ITEM_INT(it)
                };
                out.push(Outgoing {
                    msg,
                    to: Dest::Reply,
                });
            }
            None => out.push(Outgoing {
                msg: ack(gcs, ty, MavMissionResult::MAV_MISSION_INVALID_SEQUENCE),
                to: Dest::Reply,
            }),
        }
    }

    /// Handles a mission-protocol message; returns what changed. Other messages are ignored.
    pub fn handle(
        &mut self,
        from: MavHeader,
        msg: &MavMessage,
        now_ms: u64,
        out: &mut Vec<Outgoing>,
    ) -> Change {
        let gcs = (from.system_id, from.component_id);
        let reply = |out: &mut Vec<Outgoing>, msg| {
            out.push(Outgoing {
                msg,
                to: Dest::Reply,
            })
        };
        match msg {
            MavMessage::MISSION_REQUEST_LIST(m) => {
                if slot(m.mission_type).is_some() {
                    reply(
                        out,
                        MavMessage::MISSION_COUNT(MISSION_COUNT_DATA {
                            count: self.items(m.mission_type).len() as u16,
                            target_system: gcs.0 as u8,
                            target_component: gcs.1,
                            mission_type: m.mission_type,
                            opaque_id: 0,
                        }),
                    );
                } else {
                    reply(
                        out,
                        ack(
                            gcs,
                            m.mission_type,
                            MavMissionResult::MAV_MISSION_UNSUPPORTED,
                        ),
                    );
                }
                Change::None
            }
            MavMessage::MISSION_REQUEST_INT(m) => {
                self.serve_item(gcs, m.mission_type, m.seq, false, out);
                Change::None
            }
            MavMessage::MISSION_REQUEST(m) => {
                self.serve_item(gcs, m.mission_type, m.seq, true, out);
                Change::None
            }
            MavMessage::MISSION_COUNT(m) => {
                if slot(m.mission_type).is_none() {
                    reply(
                        out,
                        ack(
                            gcs,
                            m.mission_type,
                            MavMissionResult::MAV_MISSION_UNSUPPORTED,
                        ),
                    );
                    return Change::None;
                }
                if m.count > MAX_ITEMS {
                    reply(
                        out,
                        ack(gcs, m.mission_type, MavMissionResult::MAV_MISSION_NO_SPACE),
                    );
                    return Change::None;
                }
                self.upload = None;
                if m.count == 0 {
                    self.clear(m.mission_type);
                    reply(
                        out,
                        ack(gcs, m.mission_type, MavMissionResult::MAV_MISSION_ACCEPTED),
                    );
                    return Change::Replaced(m.mission_type);
                }
                self.begin(gcs, m.mission_type, 0, m.count, now_ms, out);
                Change::None
            }
            MavMessage::MISSION_WRITE_PARTIAL_LIST(m) => {
                let Some(s) = slot(m.mission_type) else {
                    reply(
                        out,
                        ack(
                            gcs,
                            m.mission_type,
                            MavMissionResult::MAV_MISSION_UNSUPPORTED,
                        ),
                    );
                    return Change::None;
                };
                let len = self.lists[s].len() as i32;
                let start = m.start_index as i32;
                let end = if m.end_index == -1 {
                    len - 1
                } else {
                    m.end_index as i32
                };
                if start < 0 || start >= len || end < start || end >= len {
                    reply(
                        out,
                        ack(
                            gcs,
                            m.mission_type,
                            MavMissionResult::MAV_MISSION_INVALID_SEQUENCE,
                        ),
                    );
                    return Change::None;
                }
                self.upload = None;
                self.begin(
                    gcs,
                    m.mission_type,
                    start as u16,
                    end as u16 + 1,
                    now_ms,
                    out,
                );
                Change::None
            }
            MavMessage::MISSION_ITEM_INT(it) => self.item(gcs, it.clone(), false, now_ms, out),
            MavMessage::MISSION_ITEM(it) => self.item(gcs, item_to_int(it), true, now_ms, out),
            MavMessage::MISSION_CLEAR_ALL(m) => {
                let ty = m.mission_type;
                if ty == MavMissionType::MAV_MISSION_TYPE_ALL {
                    for t in [
                        MavMissionType::MAV_MISSION_TYPE_MISSION,
                        MavMissionType::MAV_MISSION_TYPE_FENCE,
                        MavMissionType::MAV_MISSION_TYPE_RALLY,
                    ] {
                        self.clear(t);
                    }
                    self.upload = None;
                    reply(out, ack(gcs, ty, MavMissionResult::MAV_MISSION_ACCEPTED));
                    return Change::Replaced(ty);
                }
                if slot(ty).is_none() {
                    reply(out, ack(gcs, ty, MavMissionResult::MAV_MISSION_UNSUPPORTED));
                    return Change::None;
                }
                if self.upload.as_ref().is_some_and(|u| u.ty == ty) {
                    self.upload = None;
                }
                self.clear(ty);
                reply(out, ack(gcs, ty, MavMissionResult::MAV_MISSION_ACCEPTED));
                Change::Replaced(ty)
            }
            _ => Change::None,
        }
    }

    fn clear(&mut self, ty: MavMissionType) {
        if let Some(s) = slot(ty) {
            self.lists[s].clear();
            if s == 0 {
                self.lists[0].push(self.home.clone());
            }
        }
    }

    fn item(
        &mut self,
        gcs: (u32, u8),
        it: MISSION_ITEM_INT_DATA,
        legacy: bool,
        now_ms: u64,
        out: &mut Vec<Outgoing>,
    ) -> Change {
        let Some(u) = self.upload.as_mut().filter(|u| u.ty == it.mission_type) else {
            // A re-sent last item whose ack was lost: repeat the ack.
            if let Some((ty, seq, g)) = self.last_done {
                if ty == it.mission_type && seq == it.seq && g == gcs {
                    out.push(Outgoing {
                        msg: ack(gcs, ty, MavMissionResult::MAV_MISSION_ACCEPTED),
                        to: Dest::Reply,
                    });
                }
            }
            return Change::None;
        };
        if legacy {
            u.legacy = true;
        }
        u.gcs = gcs;
        if it.seq != u.next {
            // Duplicate or out of order: ask again for the one wanted.
            u.last_ms = now_ms;
            let m = self.request(self.upload.as_ref().expect("checked above"));
            out.push(Outgoing {
                msg: m,
                to: Dest::Reply,
            });
            return Change::None;
        }
        if let Some(bad) = validate(&it) {
            let ty = u.ty;
            self.upload = None;
            out.push(Outgoing {
                msg: ack(gcs, ty, bad),
                to: Dest::Reply,
            });
            return Change::None;
        }
        u.items.push(it);
        u.next += 1;
        u.retries = 0;
        u.last_ms = now_ms;
        if u.next < u.end {
            let m = self.request(self.upload.as_ref().expect("checked above"));
            out.push(Outgoing {
                msg: m,
                to: Dest::Reply,
            });
            return Change::None;
        }
        let u = self.upload.take().expect("checked above");
        let s = slot(u.ty).expect("upload types are known");
        if u.start == 0 {
            self.lists[s] = u.items;
        } else {
            for (k, it) in u.items.into_iter().enumerate() {
                self.lists[s][u.start as usize + k] = it;
            }
        }
        self.last_done = Some((u.ty, u.end - 1, gcs));
        out.push(Outgoing {
            msg: ack(gcs, u.ty, MavMissionResult::MAV_MISSION_ACCEPTED),
            to: Dest::Reply,
        });
        Change::Replaced(u.ty)
    }

    /// Repeats an unanswered request, or abandons the upload (on the vehicle clock).
    pub fn tick(&mut self, now_ms: u64, out: &mut Vec<Outgoing>) {
        let Some(u) = self.upload.as_mut() else {
            return;
        };
        if now_ms < u.last_ms + RETRY_MS {
            return;
        }
        let to = Dest::Sys {
            system_id: u.gcs.0,
            component_id: u.gcs.1,
        };
        if u.retries >= MAX_RETRIES {
            let msg = ack(
                u.gcs,
                u.ty,
                MavMissionResult::MAV_MISSION_OPERATION_CANCELLED,
            );
            self.upload = None;
            out.push(Outgoing { msg, to });
            return;
        }
        u.retries += 1;
        u.last_ms = now_ms;
        let m = self.request(self.upload.as_ref().expect("checked above"));
        out.push(Outgoing { msg: m, to });
    }

    /// Vehicle time of the next retry, if an upload is waiting (lets callers skip `tick`).
    pub fn next_deadline_ms(&self) -> Option<u64> {
        self.upload.as_ref().map(|u| u.last_ms + RETRY_MS)
    }
}

/// ArduPilot-style item checks: fence items must be fence commands with a sane radius.
fn validate(it: &MISSION_ITEM_INT_DATA) -> Option<MavMissionResult> {
    if it.mission_type == MavMissionType::MAV_MISSION_TYPE_FENCE {
        match it.command {
            MavCmd::MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION
            | MavCmd::MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION => {
                if !(it.param1.is_finite() && it.param1 > 0.0) {
                    return Some(MavMissionResult::MAV_MISSION_INVALID_PARAM1);
                }
            }
            MavCmd::MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION
            | MavCmd::MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION
            | MavCmd::MAV_CMD_NAV_FENCE_RETURN_POINT => {}
            _ => return Some(MavMissionResult::MAV_MISSION_UNSUPPORTED),
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    const GCS: MavHeader = MavHeader {
        system_id: 255,
        component_id: 190,
        sequence: 0,
    };

    fn wp(seq: u16, ty: MavMissionType) -> MISSION_ITEM_INT_DATA {
        MISSION_ITEM_INT_DATA {
            seq,
            x: -353_632_610 + seq as i32,
            y: 1_491_652_300,
            z: 100.0,
            command: if ty == MavMissionType::MAV_MISSION_TYPE_FENCE {
                MavCmd::MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION
            } else {
                MavCmd::MAV_CMD_NAV_WAYPOINT
            },
            param1: 150.0,
            frame: MavFrame::MAV_FRAME_GLOBAL,
            mission_type: ty,
            ..Default::default()
        }
    }

    fn proto() -> MissionProtocol {
        MissionProtocol::new(
            vec![
                wp(0, MavMissionType::MAV_MISSION_TYPE_MISSION),
                wp(1, MavMissionType::MAV_MISSION_TYPE_MISSION),
            ],
            vec![],
        )
    }

    fn requested(out: &[Outgoing]) -> Vec<(u16, bool)> {
        out.iter()
            .filter_map(|o| match &o.msg {
                MavMessage::MISSION_REQUEST_INT(r) => Some((r.seq, false)),
                MavMessage::MISSION_REQUEST(r) => Some((r.seq, true)),
                _ => None,
            })
            .collect()
    }

    fn acks(out: &[Outgoing]) -> Vec<MavMissionResult> {
        out.iter()
            .filter_map(|o| match &o.msg {
                MavMessage::MISSION_ACK(a) => Some(a.mavtype),
                _ => None,
            })
            .collect()
    }

    fn count(n: u16, ty: MavMissionType) -> MavMessage {
        MavMessage::MISSION_COUNT(MISSION_COUNT_DATA {
            count: n,
            mission_type: ty,
            ..Default::default()
        })
    }

    #[test]
    fn upload_with_duplicates_and_timeouts_then_verbatim_download() {
        let ty = MavMissionType::MAV_MISSION_TYPE_MISSION;
        let mut p = proto();
        let mut out = Vec::new();
        p.handle(GCS, &count(3, ty), 0, &mut out);
        assert_eq!(requested(&out), vec![(0, false)]);
        out.clear();
        p.handle(GCS, &MavMessage::MISSION_ITEM_INT(wp(0, ty)), 10, &mut out);
        assert_eq!(requested(&out), vec![(1, false)]);
        out.clear();
        // Duplicate of 0: asked for 1 again.
        p.handle(GCS, &MavMessage::MISSION_ITEM_INT(wp(0, ty)), 20, &mut out);
        assert_eq!(requested(&out), vec![(1, false)]);
        out.clear();
        // Nothing for a second: re-requested to the GCS by system id.
        p.tick(1019, &mut out);
        assert!(out.is_empty());
        p.tick(1020, &mut out);
        assert_eq!(requested(&out), vec![(1, false)]);
        assert!(matches!(
            out[0].to,
            Dest::Sys {
                system_id: 255,
                component_id: 190
            }
        ));
        out.clear();
        let mut w1 = wp(1, ty);
        w1.param2 = 7.5;
        assert_eq!(
            p.handle(
                GCS,
                &MavMessage::MISSION_ITEM_INT(w1.clone()),
                1030,
                &mut out
            ),
            Change::None
        );
        let c = p.handle(
            GCS,
            &MavMessage::MISSION_ITEM_INT(wp(2, ty)),
            1040,
            &mut out,
        );
        assert_eq!(c, Change::Replaced(ty));
        assert_eq!(acks(&out), vec![MavMissionResult::MAV_MISSION_ACCEPTED]);
        assert_eq!(p.items(ty), &[wp(0, ty), w1, wp(2, ty)]);
        // Lost final ack: the re-sent last item is acked again, nothing changes.
        out.clear();
        p.handle(
            GCS,
            &MavMessage::MISSION_ITEM_INT(wp(2, ty)),
            1050,
            &mut out,
        );
        assert_eq!(acks(&out), vec![MavMissionResult::MAV_MISSION_ACCEPTED]);
        // Download, both flavours.
        out.clear();
        p.handle(
            GCS,
            &MavMessage::MISSION_REQUEST_INT(MISSION_REQUEST_INT_DATA {
                seq: 1,
                mission_type: ty,
                ..Default::default()
            }),
            0,
            &mut out,
        );
        match &out[0].msg {
            MavMessage::MISSION_ITEM_INT(it) => {
                assert_eq!(it.param2, 7.5);
                assert_eq!(it.target_system, 255);
            }
            m => panic!("{m:?}"),
        }
        out.clear();
        p.handle(
            GCS,
            &MavMessage::MISSION_REQUEST(MISSION_REQUEST_DATA {
                seq: 9,
                mission_type: ty,
                ..Default::default()
            }),
            0,
            &mut out,
        );
        assert_eq!(
            acks(&out),
            vec![MavMissionResult::MAV_MISSION_INVALID_SEQUENCE]
        );
    }

    #[test]
    fn a_vanished_gcs_is_given_up_and_fence_uploads_use_mission_request() {
        let ty = MavMissionType::MAV_MISSION_TYPE_FENCE;
        let mut p = proto();
        let mut out = Vec::new();
        p.handle(GCS, &count(2, ty), 0, &mut out);
        assert_eq!(requested(&out), vec![(0, true)]);
        out.clear();
        for k in 1..=MAX_RETRIES as u64 {
            p.tick(k * RETRY_MS, &mut out);
        }
        assert_eq!(requested(&out).len(), MAX_RETRIES as usize);
        out.clear();
        p.tick((MAX_RETRIES as u64 + 1) * RETRY_MS, &mut out);
        assert_eq!(
            acks(&out),
            vec![MavMissionResult::MAV_MISSION_OPERATION_CANCELLED]
        );
        assert!(!p.uploading());
        assert!(p.items(ty).is_empty());
    }

    #[test]
    fn legacy_items_partial_writes_and_clear() {
        let ty = MavMissionType::MAV_MISSION_TYPE_MISSION;
        let mut p = proto();
        let mut out = Vec::new();
        p.handle(
            GCS,
            &MavMessage::MISSION_WRITE_PARTIAL_LIST(
                mavlink::dialects::ardupilotmega::MISSION_WRITE_PARTIAL_LIST_DATA {
                    start_index: 1,
                    end_index: 1,
                    mission_type: ty,
                    ..Default::default()
                },
            ),
            0,
            &mut out,
        );
        assert_eq!(requested(&out), vec![(1, false)]);
        out.clear();
        let mut legacy = int_to_item(&wp(1, ty));
        legacy.z = 250.0;
        let c = p.handle(GCS, &MavMessage::MISSION_ITEM(legacy), 0, &mut out);
        assert_eq!(c, Change::Replaced(ty));
        assert_eq!(p.items(ty).len(), 2);
        assert_eq!(p.items(ty)[1].z, 250.0);
        // f32 degrees carry about 7 digits: within a metre of the original.
        assert!((p.items(ty)[1].x - wp(1, ty).x).abs() < 100);
        out.clear();
        p.handle(
            GCS,
            &MavMessage::MISSION_CLEAR_ALL(
                mavlink::dialects::ardupilotmega::MISSION_CLEAR_ALL_DATA {
                    mission_type: ty,
                    ..Default::default()
                },
            ),
            0,
            &mut out,
        );
        assert_eq!(p.items(ty).len(), 1, "home stays at seq 0");
        // Bad fence radius is refused.
        out.clear();
        let f = MavMissionType::MAV_MISSION_TYPE_FENCE;
        p.handle(GCS, &count(1, f), 0, &mut out);
        let mut bad = wp(0, f);
        bad.param1 = f32::NAN;
        p.handle(GCS, &MavMessage::MISSION_ITEM_INT(bad), 0, &mut out);
        assert_eq!(
            acks(&out),
            vec![MavMissionResult::MAV_MISSION_INVALID_PARAM1]
        );
    }
}
