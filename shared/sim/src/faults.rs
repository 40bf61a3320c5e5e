//! LDV faults injected into a recorded stream, for fault-detection studies: the simulator's
//! sensors fail only by dropping out; these are the faults that keep reporting "valid".

use ldvnav_samples::{LdvDoppler, ldv_status};

/// A beam fault from a given sample on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LdvFault {
    /// A constant offset added to the forward beam's frequency [Hz].
    ForwardBias(f64),
    /// The backward beam's tracker freezes: it repeats the frequency of the first faulty
    /// sample whenever it reports valid.
    BackwardStuck,
}

/// Applies `fault` to `ldv[from..]` in place (samples where the beam is flagged invalid are left
/// alone: a dead tracker still reports its validity).
pub fn inject(ldv: &mut [LdvDoppler], from: usize, fault: LdvFault) {
    let Some(first) = ldv.get(from) else {
        return;
    };
    let frozen = first.doppler_bwd_hz;
    for s in &mut ldv[from..] {
        match fault {
            LdvFault::ForwardBias(hz) if s.status & ldv_status::FWD_VALID != 0 => {
                s.doppler_fwd_hz += hz;
            }
            LdvFault::BackwardStuck if s.status & ldv_status::BWD_VALID != 0 => {
                s.doppler_bwd_hz = frozen;
            }
            _ => {}
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn faults_touch_only_their_beam_from_the_given_sample() {
        let s = |i: u64| LdvDoppler {
            t_ns: i,
            seq: i,
            doppler_fwd_hz: 1e6 + i as f64,
            doppler_bwd_hz: 2e6 + i as f64,
            status: ldv_status::BOTH_VALID,
            reserved: 0,
        };
        let orig: Vec<LdvDoppler> = (0..5).map(s).collect();
        let mut a = orig.clone();
        inject(&mut a, 2, LdvFault::ForwardBias(30.0));
        assert_eq!(a[1], orig[1]);
        assert_eq!(a[3].doppler_fwd_hz, orig[3].doppler_fwd_hz + 30.0);
        assert_eq!(a[3].doppler_bwd_hz, orig[3].doppler_bwd_hz);
        let mut b = orig.clone();
        inject(&mut b, 2, LdvFault::BackwardStuck);
        assert!(
            b[2..]
                .iter()
                .all(|x| x.doppler_bwd_hz == orig[2].doppler_bwd_hz)
        );
        assert_eq!(b[4].doppler_fwd_hz, orig[4].doppler_fwd_hz);
    }
}
