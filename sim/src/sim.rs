//! The session generator: stride plan, kinematics, IMU physics, labels, faults.

use crate::subject::{blend, smoothstep, Subject};
use exo_gait::recording::{transition_flags, Labels, Recording, Stride};
use exo_schemas::{SensorLayout, Terrain};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use std::f64::consts::{PI, TAU};

const G: f64 = 9.81;

/// Faults that can be injected into a recording (for tests of the edge's safety checks).
#[derive(Debug, Clone, Default, serde::Serialize, serde::Deserialize)]
pub struct Faults {
    /// Probability that a sample is dropped (its row is missing).
    pub drop_p: f64,
    /// Standard deviation of timestamp jitter, s.
    pub jitter_s: f64,
    /// NaN bursts per minute (each 50 ms on one channel).
    pub nan_bursts_per_min: f64,
    /// Stuck-channel episodes per minute (each 1 s, the channel repeats one value).
    pub stuck_per_min: f64,
    /// Accelerometer full scale in m/s² (values clip at ±this); 0 = no saturation.
    pub acc_full_scale: f64,
}

fn nrm(rng: &mut impl Rng, sd: f64) -> f64 {
    if sd <= 0.0 {
        return 0.0;
    }
    Normal::new(0.0, sd).expect("finite").sample(rng)
}

/// Terrain mix of a session, as fractions of walking strides (the proportions of the
/// `gt-hipexo` circuits: mostly level ground, ramps and stairs in between).
const EXCURSIONS: [(Terrain, f64, (usize, usize)); 4] = [
    (Terrain::SLA, 0.13, (5, 9)),
    (Terrain::SLD, 0.12, (5, 9)),
    (Terrain::SA, 0.055, (4, 7)),
    (Terrain::SD, 0.065, (4, 7)),
];

/// Plans the reference-leg strides of a session of `duration_s`.
pub fn plan_session(rng: &mut ChaCha8Rng, subj: &Subject, duration_s: f64) -> Vec<Stride> {
    let mut out = Vec::new();
    let mut t = 0.0;
    while t < duration_s {
        // Standing.
        let stand = rng.gen_range(2.0..5.0);
        out.push(Stride {
            t0: t,
            dur: stand,
            from: Terrain::ST,
            to: Terrain::ST,
            amp: 1.0,
            standing: true,
            first: false,
            last: false,
        });
        t += stand;
        if t >= duration_s {
            break;
        }
        // A walking bout: LW, then excursions back and forth through LW.
        let mut seq: Vec<(Terrain, usize)> = vec![(Terrain::LW, rng.gen_range(6..18))];
        let n_exc = rng.gen_range(1..4);
        for _ in 0..n_exc {
            let total_w: f64 = EXCURSIONS.iter().map(|e| e.1).sum();
            let mut u: f64 = rng.gen::<f64>() * total_w;
            let mut pick = EXCURSIONS[0];
            for e in EXCURSIONS {
                if u < e.1 {
                    pick = e;
                    break;
                }
                u -= e.1;
            }
            seq.push((pick.0, rng.gen_range(pick.2 .0..=pick.2 .1)));
            seq.push((Terrain::LW, rng.gen_range(5..14)));
        }
        let mut speed = 1.0 + nrm(rng, 0.04);
        let mut jitter_prev = 0.0;
        let mut prev = Terrain::ST;
        let mut first = true;
        let total: usize = seq.iter().map(|s| s.1).sum();
        let mut k = 0;
        for (terrain, n) in seq {
            for _ in 0..n {
                k += 1;
                let g = subj.gait(terrain);
                // Speed: slow drift and occasional deliberate changes.
                speed = (speed + nrm(rng, 0.003)).clamp(0.85, 1.2);
                if rng.gen_bool(0.01) {
                    speed = (speed * (1.0 + nrm(rng, 0.05))).clamp(0.85, 1.2);
                }
                let from_f = subj.gait(prev).stride_factor;
                let factor = if prev != terrain && prev != Terrain::ST {
                    0.5 * (from_f + g.stride_factor)
                } else {
                    g.stride_factor
                };
                let mut dur = subj.stride_lw_s * factor * speed * (1.0 + nrm(rng, g.stride_cv));
                if rng.gen_bool(g.irregular_p) {
                    // A hesitation (long stride) or a hurried step (short one).
                    dur *= if rng.gen_bool(0.6) {
                        rng.gen_range(1.25..1.7)
                    } else {
                        rng.gen_range(0.7..0.85)
                    };
                }
                if first {
                    dur *= 1.1;
                }
                // Heel strikes scatter around the smooth stride clock.
                let jitter = nrm(rng, g.hs_jitter * dur);
                dur = (dur + jitter - jitter_prev).max(0.6 * dur);
                jitter_prev = jitter;
                let from = if first { Terrain::ST } else { prev };
                let amp = (subj.stride_lw_s * g.stride_factor / dur)
                    .powf(0.5)
                    .clamp(0.8, 1.2)
                    * (1.0 + nrm(rng, 0.03));
                out.push(Stride {
                    t0: t,
                    dur: dur.max(0.5),
                    from,
                    to: terrain,
                    amp,
                    standing: false,
                    first,
                    last: k == total,
                });
                t += dur.max(0.5);
                prev = terrain;
                first = false;
            }
        }
    }
    out
}

/// Builds the other leg's strides from the reference strides: its heel strike falls at
/// `offset` of each reference stride; half strides open and close each bout.
pub fn contralateral(strides: &[Stride], offset: f64) -> Vec<Stride> {
    let mut out = Vec::new();
    let mut i = 0;
    while i < strides.len() {
        let s = strides[i];
        if s.standing {
            out.push(s);
            i += 1;
            continue;
        }
        // A bout: strides[i..j].
        let mut j = i;
        while j < strides.len() && !strides[j].standing {
            j += 1;
        }
        let bout = &strides[i..j];
        let hs: Vec<f64> = bout.iter().map(|s| s.t0 + offset * s.dur).collect();
        let start = bout[0].t0;
        let end = bout[bout.len() - 1].t0 + bout[bout.len() - 1].dur;
        out.push(Stride {
            t0: start,
            dur: hs[0] - start,
            from: Terrain::ST,
            to: bout[0].to,
            amp: bout[0].amp,
            standing: false,
            first: true,
            last: false,
        });
        for k in 0..hs.len() {
            let t1 = if k + 1 < hs.len() { hs[k + 1] } else { end };
            let from = bout[k].to;
            let to = if k + 1 < bout.len() {
                bout[k + 1].to
            } else {
                bout[k].to
            };
            let last = k + 1 == hs.len();
            out.push(Stride {
                t0: hs[k],
                dur: t1 - hs[k],
                from,
                to,
                amp: 0.5 * (bout[k].amp + bout[(k + 1).min(bout.len() - 1)].amp),
                standing: false,
                first: false,
                last,
            });
        }
        i = j;
    }
    out
}

/// Kinematic state of one leg at one instant.
#[derive(Debug, Clone, Copy, Default)]
struct LegState {
    phase: f64,
    rate_hz: f64,
    /// Thigh angle to the vertical (flexion +), rad, and its first two time derivatives.
    th: f64,
    om: f64,
    al: f64,
    toe_off_phase: f64,
}

struct Cursor {
    i: usize,
}

impl Cursor {
    fn at<'a>(&mut self, strides: &'a [Stride], t: f64) -> &'a Stride {
        while self.i + 1 < strides.len() && strides[self.i + 1].t0 <= t {
            self.i += 1;
        }
        &strides[self.i]
    }
}

fn leg_state(subj: &Subject, s: &Stride, t: f64, gain: f64) -> LegState {
    let stand = subj.gait(Terrain::ST);
    if s.standing {
        return LegState {
            th: stand.thigh.a0.to_radians(),
            toe_off_phase: 2.0,
            ..Default::default()
        };
    }
    let phi = ((t - s.t0) / s.dur).clamp(0.0, 1.0 - 1e-9);
    let rate = 1.0 / s.dur;
    let ends_standing = s.last;
    let amp = s.amp * gain;
    let (ga, gb) = (subj.gait(s.from), subj.gait(s.to));
    // Curves: blend from the start terrain to the end terrain across the stride; a bout's first
    // stride grows out of standing, its last one settles into standing.
    let (mut v, mut d1, mut d2) = if s.from != s.to {
        blend(&ga.thigh, &gb.thigh, phi, smoothstep(phi))
    } else {
        gb.thigh.eval(phi)
    };
    let mean = gb.thigh.a0;
    v = mean + amp * (v - mean);
    d1 *= amp;
    d2 *= amp;
    if ends_standing {
        let w = smoothstep(phi);
        let (sv, sd1, sd2) = (stand.thigh.a0, 0.0, 0.0);
        let (dv, dd1, dd2) = (sv - v, sd1 - d1, sd2 - d2);
        v += w.0 * dv;
        let nd1 = d1 + w.1 * dv + w.0 * dd1;
        let nd2 = d2 + w.2 * dv + 2.0 * w.1 * dd1 + w.0 * dd2;
        d1 = nd1;
        d2 = nd2;
    }
    let toe = if s.from != s.to {
        0.5 * (ga.toe_off + gb.toe_off)
    } else {
        gb.toe_off
    };
    LegState {
        phase: phi,
        rate_hz: rate,
        th: v.to_radians(),
        om: (d1 * rate).to_radians(),
        al: (d2 * rate * rate).to_radians(),
        toe_off_phase: toe,
    }
}

/// Damped oscillation triggered at `t_hit`.
fn transient(t: f64, t_hit: f64, amp: f64, freq: f64, tau: f64) -> f64 {
    let dt = t - t_hit;
    if !(0.0..6.0 * tau).contains(&dt) {
        return 0.0;
    }
    amp * (-dt / tau).exp() * (TAU * freq * dt).sin()
}

struct ImuState {
    acc_bias: [f64; 3],
    gyro_bias: [f64; 3],
    pitch: f64,
    drift: f64,
    init: bool,
}

/// Generates one session of `duration_s` for `subj` in layout `layout` at `rate_hz`.
pub fn generate(
    subj: &Subject,
    session: &str,
    layout: &'static SensorLayout,
    rate_hz: f64,
    duration_s: f64,
    faults: &Faults,
    rng: &mut ChaCha8Rng,
) -> Recording {
    let strides = plan_session(rng, subj, duration_s);
    let other = contralateral(&strides, subj.contra_offset);
    let n = (duration_s * rate_hz).floor() as usize;
    let dt = 1.0 / rate_hz;
    let c = layout.n_channels();
    let mut channels = vec![Vec::with_capacity(n); c];
    let mut labels = Labels::default();
    let mut t_s = Vec::with_capacity(n);
    let (mut cl, mut cr) = (Cursor { i: 0 }, Cursor { i: 0 });
    let mut imu: Vec<ImuState> = (0..3)
        .map(|k| ImuState {
            acc_bias: subj.mounts[k].acc_bias,
            gyro_bias: subj.mounts[k].gyro_bias,
            pitch: 0.0,
            drift: 0.0,
            init: false,
        })
        .collect();
    let mut last_hs = [-10.0f64; 2];
    let (mut prev_l, mut prev_r): (Option<Stride>, Option<Stride>) = (None, None);
    let mut prev_phase = [0.0f64; 2];
    // Slow heading changes of the circuit (turns), rad/s.
    let mut yaw_rate = 0.0f64;
    let mut turn_left = 0.0f64;
    let hip_swap = layout.id == "hipexo10";
    let mut row = vec![0f64; c];
    for i in 0..n {
        let t = i as f64 * dt;
        let sl = *cl.at(&strides, t);
        let sr = *cr.at(&other, t);
        let l = leg_state(subj, &sl, t, 1.0);
        let r = leg_state(subj, &sr, t, subj.right_gain);
        // Events.
        let new_l = prev_l.map(|p| p != sl).unwrap_or(false);
        let new_r = prev_r.map(|p| p != sr).unwrap_or(false);
        let hs_l = new_l && !sl.standing && !sl.first;
        let hs_r = new_r && !sr.standing && !sr.first;
        // The end of a bout (first standing sample) is a final contact of both feet.
        let stop = new_l && sl.standing && prev_l.map(|p| !p.standing).unwrap_or(false);
        if hs_l || stop {
            last_hs[0] = t;
        }
        if hs_r || stop {
            last_hs[1] = t;
        }
        let to_l = !sl.standing && prev_phase[0] < l.toe_off_phase && l.phase >= l.toe_off_phase;
        let to_r = !sr.standing && prev_phase[1] < r.toe_off_phase && r.phase >= r.toe_off_phase;
        prev_phase = [
            if new_l { 0.0 } else { l.phase },
            if new_r { 0.0 } else { r.phase },
        ];
        prev_l = Some(sl);
        prev_r = Some(sr);

        // Pelvis: anterior tilt λ (two bumps per stride), vertical bounce and fore-aft surges
        // at step frequency, lateral sway at stride frequency.
        let walking = !sl.standing;
        let gl = subj.gait(sl.to);
        let (tl, tl1, tl2) = if walking {
            let (ga, gb) = (subj.gait(sl.from), gl);
            if sl.from != sl.to {
                blend(
                    &ga.pelvis_tilt,
                    &gb.pelvis_tilt,
                    l.phase,
                    smoothstep(l.phase),
                )
            } else {
                gb.pelvis_tilt.eval(l.phase)
            }
        } else {
            (subj.gait(Terrain::ST).pelvis_tilt.a0, 0.0, 0.0)
        };
        let lam = (tl + subj.tilt_offset_deg).to_radians();
        let lam1 = (tl1 * l.rate_hz).to_radians();
        let lam2 = (tl2 * l.rate_hz * l.rate_hz).to_radians();
        let env = if walking { sl.amp.min(1.2) } else { 0.0 };
        let w2 = 2.0 * TAU * l.rate_hz; // step angular frequency
        let ph2 = 2.0 * TAU * l.phase;
        let bounce = gl.bounce_m * env;
        let a_up = bounce * w2 * w2 * ph2.cos()
            + transient(t, last_hs[0], gl.impact, 16.0, 0.025)
            + transient(t, last_hs[1], gl.impact, 16.0, 0.025);
        let a_fwd = -1.3 * env * ph2.sin();
        let a_lat = 0.6 * env * (TAU * l.phase).sin();
        // Transverse rotation and obliquity of the pelvis, plus turns of the circuit.
        if walking && turn_left <= 0.0 && rng.gen_bool((0.05 * dt).min(1.0)) {
            turn_left = rng.gen_range(1.5..3.0);
            yaw_rate = if rng.gen_bool(0.5) { 1.0 } else { -1.0 } * rng.gen_range(0.4..0.8);
        }
        if turn_left > 0.0 {
            turn_left -= dt;
        } else {
            yaw_rate *= 0.98;
        }
        let yaw_osc = 4f64.to_radians() * TAU * l.rate_hz * env * (TAU * l.phase).cos();
        let roll_osc = 3f64.to_radians() * TAU * l.rate_hz * env * (TAU * l.phase + 0.7).cos();
        let pel_yaw = yaw_rate * env.min(1.0) + yaw_osc;

        // Accelerometer of a sensor on a segment rotating about the hip: specific force in the
        // world (X forward, Z up) = hip acceleration + tangential + centripetal terms - gravity.
        let hip_acc = (a_fwd, a_up);
        let seg_force = |th: f64, om: f64, al: f64, along: f64, normal: f64| -> (f64, f64) {
            // Thigh: down vector d = (sin θ, -cos θ), anterior normal n = (cos θ, sin θ).
            let (s, co) = th.sin_cos();
            let (d, nn) = ((s, -co), (co, s));
            let ax = hip_acc.0
                + along * (al * nn.0 - om * om * d.0)
                + normal * (-al * d.0 - om * om * nn.0);
            let az = hip_acc.1
                + along * (al * nn.1 - om * om * d.1)
                + normal * (-al * d.1 - om * om * nn.1);
            (ax, az + G)
        };
        // Rows of the three IMUs in their own frames.
        let mut imu_rows = [[0f64; 7]; 3];
        for (k, (leg, hs_t)) in [(l, last_hs[0]), (r, last_hs[1])].into_iter().enumerate() {
            let m = &subj.mounts[k];
            let (fx, fz) = seg_force(leg.th, leg.om, leg.al, m.along_m, m.normal_m);
            let th_s = leg.th + m.pitch_err;
            let (s, co) = th_s.sin_cos();
            // Sensor x: proximal along the thigh (-d), z: anterior (n), y: mediolateral.
            let ax = fx * -s + fz * co;
            let az = fx * co + fz * s;
            let wob = transient(t, hs_t, 1.2 * env, 10.0, 0.05);
            let imp = transient(t, hs_t, 2.5 * gl.impact, 20.0, 0.02);
            let lat = 0.8 * env * (TAU * leg.phase + 1.0).sin();
            let ab = 3f64.to_radians() * TAU * leg.rate_hz * env * (TAU * leg.phase).sin();
            let rot = 5f64.to_radians() * TAU * leg.rate_hz * env * (TAU * leg.phase + 0.5).cos();
            imu_rows[k] = [
                ax + imp,
                lat + m.roll_err * az,
                az + wob,
                rot + pel_yaw * 0.5,
                leg.om - m.roll_err * ab,
                ab + m.roll_err * leg.om,
                th_s,
            ];
        }
        {
            // Pelvis IMU, posterior pelvis: offset above (along) and behind (normal) the hips.
            let m = &subj.mounts[2];
            let (s, co) = lam.sin_cos();
            let up = (s, co);
            let back = (-co, s);
            // d(up)/dλ = (cos, -sin) = -back ; d(back)/dλ = (sin, cos) = up
            let ax = a_fwd
                + m.along_m * (-lam2 * back.0 - lam1 * lam1 * up.0)
                + m.normal_m * (lam2 * up.0 - lam1 * lam1 * back.0);
            let az = a_up
                + m.along_m * (-lam2 * back.1 - lam1 * lam1 * up.1)
                + m.normal_m * (lam2 * up.1 - lam1 * lam1 * back.1);
            let f = (ax, az + G);
            let lam_s = lam + m.pitch_err;
            let (s, co) = lam_s.sin_cos();
            let (up_s, back_s) = ((s, co), (-co, s));
            imu_rows[2] = [
                f.0 * up_s.0 + f.1 * up_s.1,
                a_lat + m.roll_err * (f.0 * up_s.0 + f.1 * up_s.1) * 0.1,
                f.0 * back_s.0 + f.1 * back_s.1,
                pel_yaw,
                lam1,
                roll_osc,
                lam_s,
            ];
        }
        // Sensor noise, bias random walk, onboard pitch filter (lag + slow drift).
        for (k, st) in imu.iter_mut().enumerate() {
            let m = &subj.mounts[k];
            let row6 = &mut imu_rows[k];
            for a in 0..3 {
                st.acc_bias[a] += nrm(rng, 2e-4);
                st.gyro_bias[a] += nrm(rng, 2e-5);
                row6[a] += st.acc_bias[a] + nrm(rng, m.acc_noise);
                row6[3 + a] += st.gyro_bias[a] + nrm(rng, m.gyro_noise);
            }
            st.drift += nrm(rng, 0.3f64.to_radians() / (60.0 * rate_hz).sqrt());
            let target = row6[6] + st.drift;
            if !st.init {
                st.pitch = target;
                st.init = true;
            }
            st.pitch += (target - st.pitch) * (1.0 - (-dt / m.pitch_lag_s).exp());
            row6[6] = st.pitch + nrm(rng, 0.002);
        }
        // Map to the layout.
        if hip_swap {
            // hipexo10: encoders give the hip angle = thigh angle to the vertical + anterior
            // pelvic tilt (flexion), sign-flipped (flexion negative), and its rate. In the
            // gt-hipexo recordings the `hip_l_*` columns move half a cycle from the `phase_l`
            // reference (peak hip extension at φ ≈ 0.97, peak flexion at φ ≈ 0.30, where the
            // normative curve of Winter 2009 has them at ≈ 0.55 and ≈ 0.87 after heel strike):
            // the columns are emitted the same way, so simulated and real data interchange.
            let hip = |leg: &LegState| -(leg.th + lam);
            let hipv = |leg: &LegState| -(leg.om + lam1);
            let en = subj.encoder_noise;
            let p = &imu_rows[2];
            row[0] = hip(&r) + nrm(rng, en);
            row[1] = hip(&l) + nrm(rng, en);
            row[2] = hipv(&r) + nrm(rng, 20.0 * en);
            row[3] = hipv(&l) + nrm(rng, 20.0 * en);
            // Back-pack IMU frame: x forward, y down, z left; gyro about the same axes.
            let (s, co) = (lam + subj.mounts[2].pitch_err).sin_cos();
            let f_up_s = p[0];
            let f_back_s = p[2];
            // Recover the world specific force, then project on forward/down of the tilted pack.
            let fx = f_up_s * s - f_back_s * co;
            let fz = f_up_s * co + f_back_s * s;
            let fwd = (co, -s);
            let down = (-s, -co);
            row[4] = p[5]; // roll (obliquity) rate about x
            row[5] = -p[3]; // yaw rate about the down axis
            row[6] = p[4]; // anterior tilt rate about z (left)
            row[7] = fx * fwd.0 + fz * fwd.1;
            row[8] = fx * down.0 + fz * down.1;
            row[9] = p[1];
        } else {
            for (k, r6) in imu_rows.iter().enumerate() {
                for a in 0..7 {
                    row[k * 7 + a] = r6[a];
                }
            }
        }
        for (j, v) in row.iter().enumerate() {
            channels[j].push(*v as f32);
        }
        t_s.push(t);
        let lab_phase = if walking { l.phase } else { 0.0 };
        labels.phase.push(lab_phase as f32);
        labels.phase_rate.push(if walking {
            (l.rate_hz / rate_hz) as f32
        } else {
            0.0
        });
        labels
            .phase_other
            .push(if sr.standing { 0.0 } else { r.phase as f32 });
        labels
            .terrain
            .push(if walking { sl.to } else { Terrain::ST });
        labels.heel_strike.push(hs_l || stop);
        labels.toe_off.push(to_l);
        labels.heel_strike_other.push(hs_r || stop);
        labels.toe_off_other.push(to_r);
    }
    labels.transition = transition_flags(&t_s, &labels.terrain, &labels.phase_rate, rate_hz);
    let mut rec = Recording {
        subject: subj.id.clone(),
        session: session.to_string(),
        layout: layout.id,
        rate_hz,
        t_s,
        channels,
        labels,
        strides,
    };
    apply_faults(&mut rec, faults, rng);
    rec
}

fn apply_faults(rec: &mut Recording, f: &Faults, rng: &mut ChaCha8Rng) {
    let n = rec.len();
    if n == 0 {
        return;
    }
    let c = rec.channels.len();
    let minutes = n as f64 / rec.rate_hz / 60.0;
    let burst = |rate: f64, rng: &mut ChaCha8Rng| -> usize {
        let lambda = rate * minutes;
        (0..((lambda * 3.0).ceil() as usize + 1))
            .filter(|_| rng.gen_bool((lambda / ((lambda * 3.0).ceil() + 1.0)).min(1.0)))
            .count()
    };
    for _ in 0..burst(f.nan_bursts_per_min, rng) {
        let (ch, at) = (rng.gen_range(0..c), rng.gen_range(0..n));
        let len = (0.05 * rec.rate_hz).ceil() as usize;
        for i in at..(at + len).min(n) {
            rec.channels[ch][i] = f32::NAN;
        }
    }
    for _ in 0..burst(f.stuck_per_min, rng) {
        let (ch, at) = (rng.gen_range(0..c), rng.gen_range(0..n));
        let v = rec.channels[ch][at];
        for i in at..(at + rec.rate_hz as usize).min(n) {
            rec.channels[ch][i] = v;
        }
    }
    if f.acc_full_scale > 0.0 {
        let layout = exo_schemas::layout(rec.layout).expect("known layout");
        for (j, ch) in layout.channels.iter().enumerate() {
            if ch.unit == "m/s^2" {
                for v in &mut rec.channels[j] {
                    *v = v.clamp(-f.acc_full_scale as f32, f.acc_full_scale as f32);
                }
            }
        }
    }
    if f.jitter_s > 0.0 {
        let dt = 1.0 / rec.rate_hz;
        for (i, t) in rec.t_s.iter_mut().enumerate() {
            *t = i as f64 * dt + nrm(rng, f.jitter_s).clamp(-0.45 * dt, 0.45 * dt);
        }
        if let Some(t0) = rec.t_s.first_mut() {
            *t0 = t0.max(0.0);
        }
    }
    if f.drop_p > 0.0 {
        let keep: Vec<bool> = (0..n).map(|_| !rng.gen_bool(f.drop_p)).collect();
        let filt = |v: &mut Vec<f32>| {
            let mut k = 0;
            v.retain(|_| {
                k += 1;
                keep[k - 1]
            })
        };
        for ch in &mut rec.channels {
            filt(ch);
        }
        let mut k = 0;
        rec.t_s.retain(|_| {
            k += 1;
            keep[k - 1]
        });
        let l = &mut rec.labels;
        filt(&mut l.phase);
        filt(&mut l.phase_rate);
        filt(&mut l.phase_other);
        macro_rules! keep_mask {
            ($v:expr) => {{
                let mut k = 0;
                $v.retain(|_| {
                    k += 1;
                    keep[k - 1]
                });
            }};
        }
        keep_mask!(l.terrain);
        keep_mask!(l.transition);
        keep_mask!(l.heel_strike);
        keep_mask!(l.toe_off);
        keep_mask!(l.heel_strike_other);
        keep_mask!(l.toe_off_other);
    }
    let _ = PI;
}
