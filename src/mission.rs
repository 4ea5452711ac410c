//! The mission protocol's download side as a transport-free state machine, shared by the
//! companion (async link) and the training environments (in-memory queue or lockstep socket),
//! so both read the mission and the fence exactly the same way.

use mavlink::dialects::ardupilotmega::*;

/// One download of all items of a mission type (MISSION_REQUEST_LIST, MISSION_COUNT, then
/// MISSION_REQUEST_INT / MISSION_ITEM_INT per item, then MISSION_ACK).
#[derive(Debug, Clone)]
pub struct Download {
    /// Which list (mission, fence, rally).
    pub ty: MavMissionType,
    /// The vehicle (sysid, compid).
    target: (u8, u8),
    /// Item count, once MISSION_COUNT arrived.
    count: Option<u16>,
    /// Items received so far, in order.
    pub items: Vec<MISSION_ITEM_INT_DATA>,
}

impl Download {
    /// A new download of `ty` from `target`.
    pub fn new(ty: MavMissionType, target: (u8, u8)) -> Self {
        Self {
            ty,
            target,
            count: None,
            items: Vec::new(),
        }
    }

    /// The request to send now (and to resend after a timeout).
    pub fn request(&self) -> MavMessage {
        let (s, c) = self.target;
        match self.count {
            None => MavMessage::MISSION_REQUEST_LIST(MISSION_REQUEST_LIST_DATA {
                target_system: s,
                target_component: c,
                mission_type: self.ty,
            }),
            Some(_) => MavMessage::MISSION_REQUEST_INT(MISSION_REQUEST_INT_DATA {
                seq: self.items.len() as u16,
                target_system: s,
                target_component: c,
                mission_type: self.ty,
            }),
        }
    }

    /// Feeds a received message; true when it advanced the transfer.
    pub fn on(&mut self, m: &MavMessage) -> bool {
        match m {
            MavMessage::MISSION_COUNT(c) if c.mission_type == self.ty && self.count.is_none() => {
                self.count = Some(c.count);
                true
            }
            MavMessage::MISSION_ITEM_INT(i)
                if i.mission_type == self.ty
                    && self.count.is_some()
                    && i.seq as usize == self.items.len() =>
            {
                self.items.push(i.clone());
                true
            }
            _ => false,
        }
    }

    /// True once every item arrived.
    pub fn done(&self) -> bool {
        self.count.is_some_and(|c| self.items.len() >= c as usize)
    }

    /// The final MISSION_ACK.
    pub fn ack(&self) -> MavMessage {
        MavMessage::MISSION_ACK(MISSION_ACK_DATA {
            target_system: self.target.0,
            target_component: self.target.1,
            mavtype: MavMissionResult::MAV_MISSION_ACCEPTED,
            mission_type: self.ty,
            opaque_id: 0,
        })
    }

    /// What the transfer is waiting for (for error messages).
    pub fn waiting_for(&self) -> String {
        match self.count {
            None => format!("MISSION_COUNT for {:?}", self.ty),
            Some(_) => format!("{:?} item {}", self.ty, self.items.len()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_two_item_download() {
        let ty = MavMissionType::MAV_MISSION_TYPE_FENCE;
        let mut d = Download::new(ty, (1, 1));
        assert!(matches!(d.request(), MavMessage::MISSION_REQUEST_LIST(_)));
        assert!(!d.on(&MavMessage::MISSION_COUNT(MISSION_COUNT_DATA {
            count: 2,
            mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
            ..Default::default()
        })));
        assert!(d.on(&MavMessage::MISSION_COUNT(MISSION_COUNT_DATA {
            count: 2,
            mission_type: ty,
            ..Default::default()
        })));
        let item = |seq| {
            MavMessage::MISSION_ITEM_INT(MISSION_ITEM_INT_DATA {
                seq,
                mission_type: ty,
                ..Default::default()
            })
        };
        assert!(!d.on(&item(1)), "out of order");
        assert!(d.on(&item(0)));
        assert!(matches!(d.request(), MavMessage::MISSION_REQUEST_INT(r) if r.seq == 1));
        assert!(!d.on(&item(0)), "duplicate");
        assert!(d.on(&item(1)));
        assert!(d.done());
    }
}
