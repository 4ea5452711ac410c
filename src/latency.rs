//! The link latency, measured: TIMESYNC round trips (message 111, as ArduPilot and PX4 answer
//! them) turned into a one-way latency the companion compensates, all flight long.
//!
//! The companion sends TIMESYNC { tc1 = 0, ts1 = its own clock } with every decision; the
//! vehicle answers { tc1 = its clock, ts1 echoed }. On a real-time link the sample is half the
//! round trip on the companion's clock (`ts1` to the reply's arrival), scaled to vehicle time
//! by the clock rate of a sped-up SITL. Against a lockstep SITL the companion's clock *is* the
//! vehicle's (it advances it), so the vehicle's own stamp gives the uplink directly:
//! `tc1 - ts1`. Only a reply from the vehicle flown, to a request still outstanding, counts
//! (each request once): garbage, duplicates, other systems' replies and vehicle-initiated
//! requests (tc1 = 0) never move the estimate. The compensated latency is the median of the
//! last [`WINDOW`] samples, so one late reply does not move it and a latency that jumps
//! mid-flight is followed within a few decisions. Pure: no clock, no socket; the drivers pass
//! the times in.

use mavlink::dialects::ardupilotmega::{MavMessage, TIMESYNC_DATA};
use serde::{Deserialize, Deserializer, Serialize, Serializer};
use std::collections::VecDeque;

/// Samples the compensated latency is the median of: about 4.5 s of decisions.
pub const WINDOW: usize = 9;
/// Requests kept outstanding (older ones are forgotten, their replies then ignored).
const PENDING: usize = 16;
/// A one-way sample above this (ms) is not a latency but a stale reply.
pub const MAX_SAMPLE_MS: f64 = 5000.0;
/// Requests without a single valid reply after which the vehicle is taken not to answer.
pub const UNANSWERED_AFTER: u32 = 6;
/// The one warning a flight prints when the vehicle does not answer.
pub const UNANSWERED_WARNING: &str = "warning: the vehicle does not answer TIMESYNC: the link \
    latency is not measured and the flight goes on uncompensated (give --link-latency-ms MS to \
    compensate a known one)";

/// What `--link-latency-ms` says: measure it, or a fixed value.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum LinkLatency {
    /// Measured by TIMESYNC all flight long, the median of recent samples compensated.
    #[default]
    Auto,
    /// A fixed one-way latency, ms (0 = no compensation, no TIMESYNC sent).
    Fixed(f64),
}

impl LinkLatency {
    /// Parses `auto` or a number of ms (0 and up).
    pub fn parse(s: &str) -> Result<Self, String> {
        let t = s.trim();
        if t.eq_ignore_ascii_case("auto") {
            return Ok(LinkLatency::Auto);
        }
        match t.parse::<f64>() {
            Ok(ms) if ms.is_finite() && (0.0..=MAX_SAMPLE_MS).contains(&ms) => {
                Ok(LinkLatency::Fixed(ms))
            }
            _ => Err(format!(
                "`{s}`: `auto` (measured by TIMESYNC) or ms in [0, {MAX_SAMPLE_MS}]"
            )),
        }
    }

    /// Whether TIMESYNC is sent (the latency is measured).
    pub fn measures(self) -> bool {
        self == LinkLatency::Auto
    }

    /// The latency to compensate now, ms: the fixed value, or the measurement (0 before the
    /// first sample).
    pub fn compensate_ms(self, est: &LatencyEstimator, rate: f64) -> f64 {
        match self {
            LinkLatency::Fixed(ms) => ms,
            LinkLatency::Auto => est.current_ms().map_or(0.0, |ms| ms * rate),
        }
    }
}

impl std::fmt::Display for LinkLatency {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            LinkLatency::Auto => f.write_str("auto"),
            LinkLatency::Fixed(ms) => write!(f, "{ms}"),
        }
    }
}

impl Serialize for LinkLatency {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match self {
            LinkLatency::Auto => s.serialize_str("auto"),
            LinkLatency::Fixed(ms) => s.serialize_f64(*ms),
        }
    }
}

impl<'de> Deserialize<'de> for LinkLatency {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum Raw {
            Ms(f64),
            Word(String),
        }
        match Raw::deserialize(d)? {
            Raw::Ms(ms) => LinkLatency::parse(&ms.to_string()),
            Raw::Word(w) => LinkLatency::parse(&w),
        }
        .map_err(serde::de::Error::custom)
    }
}

/// Which clock the companion stamps its requests with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Clock {
    /// Its own monotonic clock (a real-time link): the sample is half the round trip.
    Wall,
    /// The vehicle's (a lockstep SITL the companion advances): the sample is `tc1 - ts1`.
    Vehicle,
}

/// The measured latency of a flight (or of an evaluation's flights) and what was compensated:
/// result.json's and eval's `link_latency_ms`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LatencyReport {
    /// `auto` (measured) or the fixed ms given.
    pub setting: LinkLatency,
    /// Median of the one-way samples, ms (null: none measured).
    pub measured_median: Option<f64>,
    /// 95th percentile of the samples, ms (null: none measured).
    pub measured_p95: Option<f64>,
    /// The latency compensated at the end (the release, or the last decision), ms.
    pub compensated: f64,
    /// Valid TIMESYNC samples.
    pub samples: u64,
}

impl<'de> Deserialize<'de> for LatencyReport {
    /// A report, or a bare number of ms (files written before the latency was measured: it
    /// was what `--link-latency-ms` fixed and compensated).
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        #[derive(Deserialize)]
        #[serde(deny_unknown_fields)]
        struct Full {
            setting: LinkLatency,
            measured_median: Option<f64>,
            measured_p95: Option<f64>,
            compensated: f64,
            #[serde(default)]
            samples: u64,
        }
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum Raw {
            Ms(f64),
            Full(Full),
        }
        Ok(match Raw::deserialize(d)? {
            Raw::Ms(ms) => LatencyReport {
                setting: LinkLatency::Fixed(ms),
                compensated: ms,
                ..LatencyReport::default()
            },
            Raw::Full(f) => LatencyReport {
                setting: f.setting,
                measured_median: f.measured_median,
                measured_p95: f.measured_p95,
                compensated: f.compensated,
                samples: f.samples,
            },
        })
    }
}

impl Default for LatencyReport {
    /// Nothing measured, nothing compensated (`--link-latency-ms 0`): what a file written
    /// before the key existed flew with.
    fn default() -> Self {
        Self {
            setting: LinkLatency::Fixed(0.0),
            measured_median: None,
            measured_p95: None,
            compensated: 0.0,
            samples: 0,
        }
    }
}

impl LatencyReport {
    /// The report of an evaluation from its episodes' (median, p95, compensated, samples):
    /// the median of the medians and of the p95s, the median compensated.
    pub fn of_episodes(
        setting: LinkLatency,
        eps: impl Iterator<Item = (Option<f64>, Option<f64>, f64, u64)>,
    ) -> Self {
        let (mut med, mut p95, mut comp, mut n) = (vec![], vec![], vec![], 0u64);
        for (m, p, c, k) in eps {
            med.extend(m);
            p95.extend(p);
            comp.push(c);
            n += k;
        }
        for v in [&mut med, &mut p95, &mut comp] {
            v.sort_by(f64::total_cmp);
        }
        Self {
            setting,
            measured_median: quantile(&med, 0.5),
            measured_p95: quantile(&p95, 0.5),
            compensated: quantile(&comp, 0.5).unwrap_or(0.0),
            samples: n,
        }
    }

    /// The report of a flight: `est`'s samples in vehicle ms (times `rate`, the vehicle ms per
    /// companion ms of a sped-up SITL; 1 for a real vehicle and in lockstep) and the latency
    /// compensated at its end.
    pub fn of(setting: LinkLatency, est: &LatencyEstimator, compensated: f64, rate: f64) -> Self {
        let s: Vec<f64> = est.samples().iter().map(|ms| ms * rate).collect();
        Self::of_samples(setting, &s, compensated)
    }

    /// The report of `samples` (ms, any order) with `compensated` at the end.
    pub fn of_samples(setting: LinkLatency, samples: &[f64], compensated: f64) -> Self {
        let mut s = samples.to_vec();
        s.sort_by(f64::total_cmp);
        Self {
            setting,
            measured_median: quantile(&s, 0.5),
            measured_p95: quantile(&s, 0.95),
            compensated,
            samples: s.len() as u64,
        }
    }

    /// The console line of a measurement.
    pub fn line(&self) -> String {
        match (self.setting, self.measured_median) {
            (LinkLatency::Fixed(0.0), _) => {
                "link latency: not compensated (--link-latency-ms 0)".into()
            }
            (LinkLatency::Fixed(ms), _) => {
                format!("link latency: compensating a fixed {ms} ms (--link-latency-ms {ms})")
            }
            (LinkLatency::Auto, Some(m)) => format!(
                "link latency: measured {m:.0} ms one way (p95 {:.0} ms, {} TIMESYNC samples), \
                 compensating {:.0} ms",
                self.measured_p95.unwrap_or(m),
                self.samples,
                self.compensated
            ),
            (LinkLatency::Auto, None) => "link latency: not measured yet".into(),
        }
    }
}

/// The `q` quantile (linear between order statistics) of sorted `s`; None when empty.
fn quantile(s: &[f64], q: f64) -> Option<f64> {
    if s.is_empty() {
        return None;
    }
    let x = q.clamp(0.0, 1.0) * (s.len() - 1) as f64;
    let (i, f) = (x.floor() as usize, x.fract());
    let hi = s[(i + 1).min(s.len() - 1)];
    Some(s[i] + f * (hi - s[i]))
}

/// TIMESYNC requests out, replies in, a one-way latency estimate.
#[derive(Debug, Clone)]
pub struct LatencyEstimator {
    /// The companion's clock the requests are stamped with.
    clock: Clock,
    /// The vehicle's system id: only its replies count.
    target_sysid: u8,
    /// Our own system id: a reply addressed to another system is not ours.
    own_sysid: u8,
    /// Outstanding requests' ts1 (ns), oldest first.
    pending: VecDeque<i64>,
    /// The last ts1 sent, so each request's stamp is unique (two at the same vehicle time).
    last_ts1: i64,
    /// Recent samples (ms), oldest first: what is compensated.
    window: VecDeque<f64>,
    /// Every valid sample of the flight (ms), for the report.
    all: Vec<f64>,
    /// Requests sent.
    requests: u32,
}

impl LatencyEstimator {
    /// An estimator of the link to vehicle `target_sysid` from us (`own_sysid`), stamping
    /// with `clock`.
    pub fn new(clock: Clock, target_sysid: u8, own_sysid: u8) -> Self {
        Self {
            clock,
            target_sysid,
            own_sysid,
            pending: VecDeque::with_capacity(PENDING),
            last_ts1: i64::MIN,
            window: VecDeque::with_capacity(WINDOW),
            all: Vec::new(),
            requests: 0,
        }
    }

    /// The vehicle flown (learned from its first HEARTBEAT).
    pub fn set_target(&mut self, sysid: u8) {
        self.target_sysid = sysid;
    }

    /// The request to send at `now_ns` on the estimator's clock (target: the vehicle,
    /// component `target_comp`).
    pub fn request(&mut self, now_ns: i64, target_comp: u8) -> MavMessage {
        let ts1 = now_ns.max(self.last_ts1.saturating_add(1));
        self.last_ts1 = ts1;
        if self.pending.len() == PENDING {
            self.pending.pop_front();
        }
        self.pending.push_back(ts1);
        self.requests = self.requests.saturating_add(1);
        MavMessage::TIMESYNC(TIMESYNC_DATA {
            tc1: 0,
            ts1,
            target_system: self.target_sysid,
            target_component: target_comp,
        })
    }

    /// A TIMESYNC from system `from_sysid` received at `now_ns`: the one-way sample (ms) it
    /// gave, or None when it is not a valid reply to an outstanding request of ours.
    pub fn on_timesync(&mut self, from_sysid: u8, t: &TIMESYNC_DATA, now_ns: i64) -> Option<f64> {
        if from_sysid != self.target_sysid || t.tc1 == 0 {
            return None;
        }
        // MAVLink 2 replies name the requester; 0 (MAVLink 1, or an old autopilot) is anyone.
        if t.target_system != 0 && t.target_system != self.own_sysid {
            return None;
        }
        let i = self.pending.iter().position(|&p| p == t.ts1)?;
        let ms = match self.clock {
            Clock::Wall => (now_ns.saturating_sub(t.ts1)) as f64 / 2e6,
            Clock::Vehicle => (t.tc1.saturating_sub(t.ts1)) as f64 / 1e6,
        };
        if !(ms.is_finite() && (0.0..=MAX_SAMPLE_MS).contains(&ms)) {
            return None;
        }
        // Answered: this request (and any older, whose replies would be older news) is done.
        self.pending.drain(..=i);
        if self.window.len() == WINDOW {
            self.window.pop_front();
        }
        self.window.push_back(ms);
        self.all.push(ms);
        Some(ms)
    }

    /// The latency to compensate: the median of the recent samples (ms); None before any.
    pub fn current_ms(&self) -> Option<f64> {
        let mut w: Vec<f64> = self.window.iter().copied().collect();
        w.sort_by(f64::total_cmp);
        quantile(&w, 0.5)
    }

    /// Every valid sample so far (ms).
    pub fn samples(&self) -> &[f64] {
        &self.all
    }

    /// True once [`UNANSWERED_AFTER`] requests brought no valid reply at all: the vehicle
    /// does not answer TIMESYNC (fly uncompensated, warn once).
    pub fn unanswered(&self) -> bool {
        self.all.is_empty() && self.requests >= UNANSWERED_AFTER
    }

    /// The clock the requests are stamped with.
    pub fn clock(&self) -> Clock {
        self.clock
    }

    /// Requests sent so far.
    pub fn requests(&self) -> u32 {
        self.requests
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn reply(tc1: i64, ts1: i64, to: u8) -> TIMESYNC_DATA {
        TIMESYNC_DATA {
            tc1,
            ts1,
            target_system: to,
            target_component: 0,
        }
    }

    fn ts1_of(m: &MavMessage) -> i64 {
        match m {
            MavMessage::TIMESYNC(t) => t.ts1,
            _ => panic!("not a TIMESYNC"),
        }
    }

    #[test]
    fn a_wall_round_trip_of_300_ms_is_150_ms_one_way() {
        let mut e = LatencyEstimator::new(Clock::Wall, 1, 255);
        let m = e.request(1_000_000_000, 1);
        match &m {
            MavMessage::TIMESYNC(t) => assert_eq!((t.tc1, t.target_system), (0, 1)),
            _ => panic!(),
        }
        let ts1 = ts1_of(&m);
        // Sent at 1.000 s, answered at 1.300 s: (1.3e9 - 1.0e9) / 2 ns = 150 ms.
        let s = e.on_timesync(1, &reply(42, ts1, 255), 1_300_000_000);
        assert_eq!(s, Some(150.0));
        assert_eq!(e.current_ms(), Some(150.0));
    }

    #[test]
    fn on_the_vehicle_clock_the_sample_is_tc1_minus_ts1() {
        let mut e = LatencyEstimator::new(Clock::Vehicle, 1, 255);
        let ts1 = ts1_of(&e.request(5_000_000_000, 1));
        // The vehicle processed it 160 ms after it was sent (8 physics steps).
        let s = e.on_timesync(1, &reply(5_160_000_000, ts1, 255), 0);
        assert_eq!(s, Some(160.0));
    }

    #[test]
    fn garbage_duplicates_and_foreign_replies_do_not_move_the_estimate() {
        let mut e = LatencyEstimator::new(Clock::Wall, 1, 255);
        let ts1 = ts1_of(&e.request(0, 1));
        assert_eq!(
            e.on_timesync(1, &reply(7, ts1, 255), 200_000_000),
            Some(100.0)
        );
        let before = e.current_ms();
        // The same reply again (a duplicated frame).
        assert_eq!(e.on_timesync(1, &reply(7, ts1, 255), 900_000_000), None);
        let ts2 = ts1_of(&e.request(1_000_000_000, 1));
        // Another system's reply, a reply to another GCS, a request (tc1 = 0), a ts1 never
        // sent, a reply from the future and one older than 10 s: none counts.
        assert_eq!(e.on_timesync(2, &reply(7, ts2, 255), 1_100_000_000), None);
        assert_eq!(e.on_timesync(1, &reply(7, ts2, 254), 1_100_000_000), None);
        assert_eq!(e.on_timesync(1, &reply(0, ts2, 255), 1_100_000_000), None);
        assert_eq!(e.on_timesync(1, &reply(7, 12345, 255), 1_100_000_000), None);
        assert_eq!(e.on_timesync(1, &reply(7, ts2, 255), 500_000_000), None);
        assert_eq!(e.on_timesync(1, &reply(7, ts2, 255), 11_000_000_001), None);
        assert_eq!(e.current_ms(), before);
        assert_eq!(e.samples().len(), 1);
        // The request is still outstanding after all that: its real reply counts.
        assert_eq!(
            e.on_timesync(1, &reply(7, ts2, 0), 1_300_000_000),
            Some(150.0)
        );
    }

    #[test]
    fn one_late_reply_does_not_move_the_median_and_a_jump_is_followed() {
        let mut e = LatencyEstimator::new(Clock::Wall, 1, 255);
        let mut t = 0i64;
        let mut fly = |e: &mut LatencyEstimator, one_way_ms: i64| {
            let ts1 = ts1_of(&e.request(t, 1));
            e.on_timesync(1, &reply(1, ts1, 255), t + 2 * one_way_ms * 1_000_000);
            t += 500_000_000;
        };
        for _ in 0..WINDOW {
            fly(&mut e, 100);
        }
        fly(&mut e, 900);
        assert_eq!(e.current_ms(), Some(100.0));
        // The link slows to 250 ms: after half a window the median has followed.
        for _ in 0..WINDOW / 2 + 1 {
            fly(&mut e, 250);
        }
        assert_eq!(e.current_ms(), Some(250.0));
    }

    #[test]
    fn a_vehicle_that_never_answers_is_found_out() {
        let mut e = LatencyEstimator::new(Clock::Wall, 1, 255);
        for i in 0..UNANSWERED_AFTER {
            assert!(!e.unanswered());
            e.request(i as i64, 1);
        }
        assert!(e.unanswered());
        assert_eq!(LinkLatency::Auto.compensate_ms(&e, 1.0), 0.0);
    }

    #[test]
    fn requests_at_the_same_instant_get_distinct_stamps() {
        let mut e = LatencyEstimator::new(Clock::Vehicle, 1, 255);
        let a = ts1_of(&e.request(1000, 1));
        let b = ts1_of(&e.request(1000, 1));
        assert_eq!((a, b), (1000, 1001));
    }

    #[test]
    fn the_setting_parses_and_round_trips() {
        assert_eq!(LinkLatency::parse("auto"), Ok(LinkLatency::Auto));
        assert_eq!(LinkLatency::parse(" AUTO "), Ok(LinkLatency::Auto));
        assert_eq!(LinkLatency::parse("150"), Ok(LinkLatency::Fixed(150.0)));
        for bad in ["-1", "nan", "soon", "1e9"] {
            let e = LinkLatency::parse(bad).unwrap_err();
            assert!(e.contains("auto") && e.contains(bad), "{e}");
        }
        let j = serde_json::to_string(&[LinkLatency::Auto, LinkLatency::Fixed(20.0)]).unwrap();
        assert_eq!(j, r#"["auto",20.0]"#);
        let back: Vec<LinkLatency> = serde_json::from_str(&j).unwrap();
        assert_eq!(back, vec![LinkLatency::Auto, LinkLatency::Fixed(20.0)]);
    }

    #[test]
    fn a_report_holds_median_and_p95_and_reads_old_numbers() {
        // Samples 1..=20 ms: median 10.5, p95 at 0.95 * 19 = 18.05 -> 19.05.
        let s: Vec<f64> = (1..=20).map(f64::from).collect();
        let r = LatencyReport::of_samples(LinkLatency::Auto, &s, 10.0);
        assert_eq!(r.measured_median, Some(10.5));
        assert!((r.measured_p95.unwrap() - 19.05).abs() < 1e-12);
        assert_eq!(r.samples, 20);
        let v = serde_json::to_value(r).unwrap();
        for k in ["setting", "measured_median", "measured_p95", "compensated"] {
            assert!(v.get(k).is_some(), "{k}");
        }
        let back: LatencyReport = serde_json::from_value(v).unwrap();
        assert_eq!(back, r);
        // A file from before: the bare number it fixed.
        let old: LatencyReport = serde_json::from_str("150").unwrap();
        assert_eq!(old.setting, LinkLatency::Fixed(150.0));
        assert_eq!((old.compensated, old.measured_median), (150.0, None));
        assert!(r.line().contains("measured 10 ms"), "{}", r.line());
    }
}
