//! Sample generators shared by the tests: every field gets a distinct value derived from `i`,
//! so a swapped or dropped field shows up as a mismatch.
#![allow(dead_code)]

use ldvnav_samples::*;

pub const MS: u64 = 1_000_000;
pub const S: u64 = 1_000_000_000;

fn f(i: u64, k: u64) -> f64 {
    (i as f64) * 1.25e-3 + (k as f64) * 0.1 + 0.012_345_678_9
}

pub fn imu(i: u64) -> ImuIncrement {
    ImuIncrement {
        t_ns: i * 5 * MS,
        seq: i,
        interval_ns: 5 * MS,
        dtheta_rad: [f(i, 1), -f(i, 2), f(i, 3)],
        dv_m_per_s: [f(i, 4), f(i, 5), -f(i, 6)],
        status: imu_status::GYRO_VALID | imu_status::ACCEL_VALID,
        reserved: 0,
    }
}

pub fn ldv(i: u64) -> LdvDoppler {
    LdvDoppler {
        t_ns: i * 10 * MS + 1,
        seq: i,
        doppler_fwd_hz: 1.0e6 + f(i, 1),
        doppler_bwd_hz: 1.1e6 - f(i, 2),
        status: ldv_status::BOTH_VALID,
        reserved: 0,
    }
}

pub fn gps(i: u64) -> GpsFix {
    GpsFix {
        t_ns: i * S + 4,
        seq: i,
        lat_rad: 0.5 + f(i, 1) * 1e-6,
        lon_rad: 2.0 + f(i, 2) * 1e-6,
        height_m: 100.0 + f(i, 3),
        vel_enu_m_per_s: [f(i, 4), f(i, 5), f(i, 6)],
        pos_std_enu_m: [f(i, 7), f(i, 8), f(i, 9)],
        status: gps_status::POSITION_VALID,
        num_sats: (i % 13) as u32,
    }
}

pub fn truth(i: u64) -> TruthState {
    TruthState {
        t_ns: i * 5 * MS,
        seq: i,
        lat_rad: 0.5 + f(i, 1) * 1e-6,
        lon_rad: 2.0 + f(i, 2) * 1e-6,
        height_m: f(i, 3),
        vel_enu_m_per_s: [f(i, 4), f(i, 5), f(i, 6)],
        q_nb: [1.0, f(i, 7), f(i, 8), f(i, 9)],
        omega_ib_b_rad_per_s: [f(i, 10), f(i, 11), f(i, 12)],
        f_b_m_per_s2: [f(i, 13), f(i, 14), 9.8],
        distance_m: f(i, 15),
        segment: (i / 100) as u32,
        reserved: 0,
    }
}

pub fn align(i: u64) -> AlignmentSolution {
    AlignmentSolution {
        t_ns: i * 100 * MS + 3,
        seq: i,
        window_start_ns: 3,
        q_nb: [f(i, 1), f(i, 2), f(i, 3), f(i, 4)],
        pitch_rad: f(i, 5),
        roll_rad: f(i, 6),
        heading_rad: f(i, 7),
        lat_rad: f(i, 8),
        lon_rad: f(i, 9),
        height_m: f(i, 10),
        vel_enu_m_per_s: [f(i, 11), f(i, 12), f(i, 13)],
        att_std_rad: [f(i, 14), f(i, 15), f(i, 16)],
        phase: align_phase::COARSE,
        status: 7,
        trigger_t_ns: i * 100 * MS + 4,
        trigger_stream: 1,
        reserved: 0,
    }
}

pub fn nav(i: u64) -> NavSolution {
    NavSolution {
        t_ns: i * 5 * MS,
        seq: i,
        lat_rad: 0.5 + f(i, 1) * 1e-6,
        lon_rad: 2.0 + f(i, 2) * 1e-6,
        height_m: f(i, 3),
        vel_enu_m_per_s: [f(i, 4), f(i, 5), f(i, 6)],
        q_nb: [f(i, 7), f(i, 8), f(i, 9), f(i, 10)],
        pitch_rad: f(i, 11),
        roll_rad: f(i, 12),
        heading_rad: f(i, 13),
        dr_lat_rad: f(i, 14),
        dr_lon_rad: f(i, 15),
        dr_height_m: f(i, 16),
        pos_std_enu_m: [f(i, 17), f(i, 18), f(i, 19)],
        vel_std_enu_m_per_s: [f(i, 20), f(i, 21), f(i, 22)],
        att_std_rad: [f(i, 23), f(i, 24), f(i, 25)],
        gyro_bias_rad_per_s: [f(i, 26), f(i, 27), f(i, 28)],
        accel_bias_m_per_s2: [f(i, 29), f(i, 30), f(i, 31)],
        mode: nav_mode::LDV_2D,
        health: nav_health::LDV_AIDING,
    }
}

pub fn filter_status(i: u64) -> FilterStatus {
    FilterStatus {
        t_ns: i * 10 * MS + 1,
        seq: i,
        innovation: [f(i, 1), f(i, 2), f(i, 3), f(i, 4)],
        innovation_std: [f(i, 5), f(i, 6), f(i, 7), f(i, 8)],
        nis: f(i, 9),
        gate_threshold: 9.21,
        num_components: 2,
        decisions: filter_decision::accepted(0) | filter_decision::rejected(1),
        updates_total: i * 2,
        rejections_total: i / 3,
        ldv_calibration: [f(i, 10), f(i, 11), f(i, 12)],
        ldv_calibration_std: [f(i, 13), f(i, 14), f(i, 15)],
    }
}

pub fn heartbeat(i: u64) -> Heartbeat {
    let mut h = Heartbeat {
        wall_ns: 123_456_789_000 + i * S,
        seq: i,
        service_id: [0; 32],
        pid: 4242,
        state: service_state::READY,
        samples_out: i * 200,
        rejected_in: i,
        lost: i / 2,
        imu_gaps: i / 5,
        imu_gap_s: f(i, 16),
    };
    h.set_service_id("navfilter");
    h
}

/// A unique scratch path per test (tests run in parallel).
pub fn scratch(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("ldvnav-record-tests-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("scratch dir");
    dir.join(name)
}

/// Top-level MCAP framing of a file: (offset, opcode, body length).
pub fn top_level_records(bytes: &[u8]) -> Vec<(usize, u8, usize)> {
    let mut out = Vec::new();
    let mut off = 8;
    while off + 9 <= bytes.len() {
        let op = bytes[off];
        let len = u64::from_le_bytes(bytes[off + 1..off + 9].try_into().unwrap()) as usize;
        if off + 9 + len > bytes.len() {
            break;
        }
        out.push((off, op, len));
        off += 9 + len;
        if op == 0x02 {
            break;
        }
    }
    out
}
