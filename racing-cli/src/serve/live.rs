//! The real-time flight loop of `fly --serve`, on its own thread: the policy flies the track
//! with the simulator's own timing (policy step `T` = 1 / `policy_rate_hz`, 20 ms at 50 Hz, of
//! `T / physics_dt` RK4 steps, 20 x 1 ms), each step paced to the wall clock ([`Pacer`]).
//!
//! One step: read the knob values the viewers asked for, set them as the conditioning, act,
//! simulate `T`, then wait until the step's sim time comes due on the wall clock and publish
//! the step as a [`Frame`]. Drawing happens in the browsers, at their own frame rate, from the
//! latest frames: nothing here waits for a viewer (a viewer that falls behind skips frames).
//!
//! A flight ends on a crash or at `max_flight_s`; the next starts from the track's start pose
//! after `restart_pause`, with the knob where the viewers left it.

use std::cell::Cell;
use std::ops::ControlFlow;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use quadsim::math::rotate;
use quadsim::RaceEnv;

use racing::schedule::SlewLimiter;
use racing::RacingError;
use tokio::sync::{broadcast, watch};

use super::pacing::Pacer;
use super::protocol::{Ended, Frame, ServerMsg};
use racing::eval::{fly_until, FlightSettings, TrajectorySample};
use racing::run::LoadedPolicy;

/// Timing of the live flight.
#[derive(Clone, Debug, PartialEq)]
pub struct LiveSettings {
    /// Flight time (s) after which a flight ends and a new one starts. Default 600.
    pub max_flight_s: f64,
    /// Wall time (s) between the end of a flight and the start of the next. Default 1.5.
    pub restart_pause: Duration,
    /// Lateness (s) past which pacing restarts its schedule instead of catching up
    /// ([`Pacer`]). Default 0.1.
    pub max_lag: Duration,
    /// A slew-rate limit between the viewers' knob and the flight (`racing::schedule::SlewLimiter`,
    /// restarted every flight), or none: each value asked for is flown at once. Default none.
    pub knob_slew: Option<SlewLimiter>,
}

impl Default for LiveSettings {
    fn default() -> Self {
        Self {
            max_flight_s: 600.0,
            restart_pause: Duration::from_millis(1500),
            max_lag: Duration::from_millis(100),
            knob_slew: None,
        }
    }
}

/// Counters the flight loop keeps for `GET /api/state`.
#[derive(Debug, Default)]
pub struct Counters {
    /// Policy steps flown since the start.
    pub steps: AtomicU64,
    /// Steps late by more than `max_lag`.
    pub slips: AtomicU64,
}

/// What the flight loop reads from and writes to the server.
#[derive(Debug)]
pub struct LiveLinks {
    /// Knob values asked for by the viewers, read before every step.
    pub knob: watch::Receiver<Vec<f32>>,
    /// Encoded messages for every viewer (frames, flight ends).
    pub messages: broadcast::Sender<Arc<str>>,
    /// The latest frame.
    pub latest: watch::Sender<Option<Frame>>,
    /// Step counters.
    pub counters: Arc<Counters>,
    /// Set by the server to end the loop (checked every step, so within `T`).
    pub stop: Arc<AtomicBool>,
}

impl LiveLinks {
    fn publish(&self, msg: &ServerMsg) {
        // No viewer is connected when `send` fails; the frame is simply not seen.
        let _ = self.messages.send(Arc::from(msg.encode()));
    }

    fn stopped(&self) -> bool {
        self.stop.load(Ordering::Relaxed)
    }
}

/// Flies `lp` in `env` in real time until `links.stop` is set; see the module docs.
/// `env` should come from [`racing::eval::flight_env`] with `settings.max_flight_s`.
pub fn run(
    lp: &LoadedPolicy,
    env: &mut RaceEnv,
    settings: &LiveSettings,
    links: &LiveLinks,
) -> Result<(), RacingError> {
    let period = Duration::from_secs_f64(1.0 / env.config().policy_rate_hz);
    let flight_settings = FlightSettings {
        laps: usize::MAX,
        max_time_s: settings.max_flight_s,
    };
    let mut actor = lp.actor();
    let mut flight = 0u64;
    while !links.stopped() {
        flight += 1;
        let start = Instant::now();
        // Step k's result (sim time (k + 1) T) is published at start + (k + 1) T.
        let mut pacer = Pacer::new(period, settings.max_lag, start + period);
        let step_began = Cell::new(start);
        let busy = Cell::new(Duration::ZERO);
        let mut steps = 0u32;
        let mut slips_seen = 0;
        let mut slew = settings.knob_slew.as_ref().map(SlewLimiter::restarted);
        let summary = fly_until(
            env,
            &mut actor,
            &flight_settings,
            &mut |t, _| {
                step_began.set(Instant::now());
                SlewLimiter::flown(slew.as_mut(), t, &links.knob.borrow())
            },
            &mut |sample, env| {
                busy.set(busy.get() + step_began.get().elapsed());
                steps += 1;
                pacer.wait();
                let wall = start.elapsed().as_secs_f64();
                let frame = frame_of(
                    sample,
                    env,
                    flight,
                    sample.t / wall.max(1e-9),
                    busy.get().as_secs_f64() / (period.as_secs_f64() * steps as f64),
                );
                links.publish(&ServerMsg::Frame(frame.clone()));
                links.latest.send_replace(Some(frame));
                links.counters.steps.fetch_add(1, Ordering::Relaxed);
                if pacer.slips() > slips_seen {
                    let new = pacer.slips() - slips_seen;
                    links.counters.slips.fetch_add(new, Ordering::Relaxed);
                    slips_seen = pacer.slips();
                }
                if links.stopped() {
                    ControlFlow::Break(())
                } else {
                    ControlFlow::Continue(())
                }
            },
        )?;
        if links.stopped() {
            break;
        }
        let reason = match (&summary.crash, summary.crashed) {
            (Some(c), _) => format!("crashed: {c}"),
            (None, true) => "crashed".into(),
            (None, false) => "time limit".into(),
        };
        links.publish(&ServerMsg::Ended(Ended {
            flight,
            t: summary.flight_time,
            reason,
            lap_times: summary.lap_times,
        }));
        let resume = Instant::now() + settings.restart_pause;
        while !links.stopped() && Instant::now() < resume {
            std::thread::sleep(Duration::from_millis(20));
        }
    }
    Ok(())
}

/// The frame of one step: the trajectory sample plus what the page shows beyond it.
fn frame_of(s: &TrajectorySample, env: &RaceEnv, flight: u64, rtf: f64, load: f64) -> Frame {
    let body_x_world = rotate(&env.state().q_world_body, &nalgebra::Vector3::x());
    let mut knob = vec![0f32; env.cond_dim()];
    env.write_conditioning(&mut knob);
    Frame {
        flight,
        t: s.t,
        pos: [s.px, s.py, s.pz],
        vel: [s.vx, s.vy, s.vz],
        speed: s.speed,
        yaw_deg: body_x_world.y.atan2(body_x_world.x).to_degrees(),
        thrust: s.thrust,
        thrust_requested: env.last_thrust_requested(),
        knob,
        next_gate: s.next_gate,
        lap_times: env.lap_times().to_vec(),
        rtf,
        load,
    }
}
