//! The mission protocol over the link: downloading the mission and the fence with the shared
//! [`crate::mission::Download`] machine, and uploading `--mission FILE.toml` as a GCS would.

#![allow(deprecated)] // MISSION_REQUEST: ArduPilot still uses it.

use super::*;

#[allow(clippy::too_many_arguments)]
pub(crate) fn mission_item_int(
    seq: u16,
    cmd: MavCmd,
    frame: MavFrame,
    lat: i32,
    lon: i32,
    z: f32,
    p1: f32,
    mission_type: MavMissionType,
    target: (u8, u8),
) -> MISSION_ITEM_INT_DATA {
    MISSION_ITEM_INT_DATA {
        param1: p1,
        param2: 0.0,
        param3: 0.0,
        param4: 0.0,
        x: lat,
        y: lon,
        z,
        seq,
        command: cmd,
        target_system: target.0,
        target_component: target.1,
        frame,
        current: 0,
        autocontinue: 1,
        mission_type,
    }
}

/// Downloads all items of one mission type with the shared [`Download`] machine (5 tries
/// of 1 s per request).
pub async fn download(
    s: &mut Session,
    mission_type: MavMissionType,
) -> Result<Vec<MISSION_ITEM_INT_DATA>, FlyError> {
    let mut d = Download::new(mission_type, s.target);
    while !d.done() {
        let mut ok = false;
        for _ in 0..mission::DOWNLOAD_TRIES {
            s.send(&d.request()).await;
            if s.wait_for(mission::DOWNLOAD_WAIT, |m| d.on(m))
                .await
                .is_some()
            {
                ok = true;
                break;
            }
        }
        if !ok {
            return Err(FlyError::Mission(format!(
                "no {} after {} tries",
                d.waiting_for(),
                mission::DOWNLOAD_TRIES
            )));
        }
    }
    s.send(&d.ack()).await;
    Ok(d.items)
}

/// Uploads items of one mission type (MISSION_COUNT, answer each request, wait for the ACK).
pub async fn upload(
    s: &mut Session,
    mission_type: MavMissionType,
    items: &[MISSION_ITEM_INT_DATA],
) -> Result<(), FlyError> {
    let t = s.target;
    let count = MavMessage::MISSION_COUNT(MISSION_COUNT_DATA {
        count: items.len() as u16,
        target_system: t.0,
        target_component: t.1,
        mission_type,
        opaque_id: 0,
    });
    s.send(&count).await;
    let deadline = Instant::now() + Duration::from_secs(10);
    let mut last = Instant::now();
    while Instant::now() < deadline {
        match s.next(Duration::from_millis(500)).await {
            Some(MavMessage::MISSION_REQUEST_INT(r)) if r.mission_type == mission_type => {
                if let Some(i) = items.get(r.seq as usize) {
                    s.send(&MavMessage::MISSION_ITEM_INT(i.clone())).await;
                }
                last = Instant::now();
            }
            Some(MavMessage::MISSION_REQUEST(r)) if r.mission_type == mission_type => {
                if let Some(i) = items.get(r.seq as usize) {
                    s.send(&MavMessage::MISSION_ITEM_INT(i.clone())).await;
                }
                last = Instant::now();
            }
            Some(MavMessage::MISSION_ACK(a)) if a.mission_type == mission_type => {
                return if a.mavtype == MavMissionResult::MAV_MISSION_ACCEPTED {
                    Ok(())
                } else {
                    Err(FlyError::Mission(format!(
                        "{mission_type:?} upload refused: {:?}",
                        a.mavtype
                    )))
                };
            }
            _ => {
                if last.elapsed() > Duration::from_millis(1500) {
                    s.send(&count).await;
                    last = Instant::now();
                }
            }
        }
    }
    Err(FlyError::Mission(format!(
        "{mission_type:?} upload timed out"
    )))
}

pub(crate) async fn upload_mission(
    s: &mut Session,
    target: &Ned,
    threats: &[Threat],
) -> Result<(), FlyError> {
    let home = s.tel.home.unwrap_or_default();
    let t = s.target;
    let hg = home.geo;
    let tg = home.to_geodetic(*target);
    let mi = MavMissionType::MAV_MISSION_TYPE_MISSION;
    let items = vec![
        mission_item_int(
            0,
            MavCmd::MAV_CMD_NAV_WAYPOINT,
            MavFrame::MAV_FRAME_GLOBAL,
            units::deg_to_e7(hg.lat_deg),
            units::deg_to_e7(hg.lon_deg),
            hg.alt_m as f32,
            0.0,
            mi,
            t,
        ),
        mission_item_int(
            1,
            MavCmd::MAV_CMD_NAV_WAYPOINT,
            MavFrame::MAV_FRAME_GLOBAL_RELATIVE_ALT,
            units::deg_to_e7(tg.lat_deg),
            units::deg_to_e7(tg.lon_deg),
            (-target.d) as f32,
            0.0,
            mi,
            t,
        ),
    ];
    upload(s, mi, &items).await?;
    let fe = MavMissionType::MAV_MISSION_TYPE_FENCE;
    let items: Vec<_> = threats
        .iter()
        .enumerate()
        .map(|(i, th)| {
            let g = home.to_geodetic(Ned {
                n: th.n,
                e: th.e,
                d: 0.0,
            });
            mission_item_int(
                i as u16,
                MavCmd::MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION,
                MavFrame::MAV_FRAME_GLOBAL,
                units::deg_to_e7(g.lat_deg),
                units::deg_to_e7(g.lon_deg),
                0.0,
                th.radius_m as f32,
                fe,
                t,
            )
        })
        .collect();
    upload(s, fe, &items).await
}
