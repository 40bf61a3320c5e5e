//! The bridge's wire layout (docs/bridge.md is the reference for clients in other languages).
//!
//! A Zenoh sample on `ldvnav/<vehicle>/<topic>` carries:
//! - **payload**: the stream's `#[repr(C)]` struct exactly as it lies in iceoryx2 shared memory
//!   (little-endian, no implicit padding, the size pinned by `ldvnav-samples`' layout test);
//! - **attachment** (40 bytes + the type name): magic `LDVZ`, layout version, the payload's
//!   versioned type name, its sequence number, the time the sending bridge took it from
//!   iceoryx2 (Unix ns) and the iceoryx2 publisher id of its producer.
//!
//! The receiving side checks the attachment's type name and the payload's size against the
//! type it expects for the key's topic and refuses anything else, so a peer running another
//! version of a payload cannot put misread bytes into a set.

use ldvnav_samples::{
    AlignmentSolution, FilterStatus, GpsFix, Heartbeat, ImuIncrement, LdvDoppler, NavSolution,
};

#[cfg(target_endian = "big")]
compile_error!(
    "the bridge's wire layout is little-endian: a big-endian host would need byte swaps"
);

/// First four bytes of every attachment.
pub const MAGIC: [u8; 4] = *b"LDVZ";
/// Version of the attachment layout (not of the payloads: those carry their own `vN`).
pub const ATTACHMENT_VERSION: u8 = 1;
/// Fixed part of an attachment; the type name follows it.
pub const ATTACHMENT_HEADER: usize = 40;
/// Longest type name carried (iceoryx2's names are far shorter).
pub const MAX_TYPE_NAME: usize = 255;

/// The metadata of one bridged sample.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Attachment {
    /// The payload's versioned type name, e.g. `ldvnav.ImuIncrement.v1`.
    pub type_name: String,
    /// The payload's `seq` (the producer's sequence number).
    pub seq: u64,
    /// When the sending bridge took the sample from iceoryx2 [ns since the Unix epoch].
    pub sent_unix_ns: i64,
    /// The iceoryx2 publisher id of the producer (sequence numbers restart per producer).
    pub source: u128,
}

impl Attachment {
    /// The attachment's bytes.
    pub fn encode(&self) -> Vec<u8> {
        let name = self.type_name.as_bytes();
        let n = name.len().min(MAX_TYPE_NAME);
        let mut b = Vec::with_capacity(ATTACHMENT_HEADER + n);
        b.extend_from_slice(&MAGIC);
        b.push(ATTACHMENT_VERSION);
        b.push(0);
        b.extend_from_slice(&(n as u16).to_le_bytes());
        b.extend_from_slice(&self.seq.to_le_bytes());
        b.extend_from_slice(&self.sent_unix_ns.to_le_bytes());
        b.extend_from_slice(&self.source.to_le_bytes());
        b.extend_from_slice(&name[..n]);
        b
    }

    /// Parses an attachment; every malformation is named.
    pub fn decode(b: &[u8]) -> Result<Self, WireError> {
        if b.len() < ATTACHMENT_HEADER {
            return Err(WireError::Malformed(format!(
                "attachment of {} bytes, at least {ATTACHMENT_HEADER}",
                b.len()
            )));
        }
        if b[..4] != MAGIC {
            return Err(WireError::Malformed(format!(
                "attachment magic {:02x?}, expected \"LDVZ\"",
                &b[..4]
            )));
        }
        if b[4] != ATTACHMENT_VERSION {
            return Err(WireError::Version(b[4]));
        }
        let n = u16::from_le_bytes([b[6], b[7]]) as usize;
        if b.len() != ATTACHMENT_HEADER + n {
            return Err(WireError::Malformed(format!(
                "attachment of {} bytes, its type name length says {}",
                b.len(),
                ATTACHMENT_HEADER + n
            )));
        }
        let u64_at = |o: usize| u64::from_le_bytes(b[o..o + 8].try_into().unwrap_or_default());
        let type_name = std::str::from_utf8(&b[ATTACHMENT_HEADER..])
            .map_err(|_| WireError::Malformed("type name is not UTF-8".into()))?
            .to_string();
        Ok(Attachment {
            type_name,
            seq: u64_at(8),
            sent_unix_ns: u64_at(16) as i64,
            source: u128::from_le_bytes(b[24..40].try_into().unwrap_or_default()),
        })
    }
}

/// The payload types the bridge carries: `#[repr(C)]` structs of `u64`, `u32`, `f64` and byte
/// arrays with explicit padding fields, so every byte of a value is initialised and every bit
/// pattern of the right length is a valid value (what [`to_bytes`] and [`from_bytes`] rely on).
/// Sealed: only the types below, whose layouts `ldvnav-samples` pins.
pub trait Plain: Copy + Default + sealed::Sealed + 'static {
    /// The versioned type name (the iceoryx2 `type_name`).
    const TYPE_NAME: &'static str;
}

mod sealed {
    pub trait Sealed {}
}

macro_rules! plain {
    ($($t:ty => $name:literal),* $(,)?) => {$(
        impl sealed::Sealed for $t {}
        impl Plain for $t {
            const TYPE_NAME: &'static str = $name;
        }
    )*};
}

plain!(
    ImuIncrement => "ldvnav.ImuIncrement.v1",
    LdvDoppler => "ldvnav.LdvDoppler.v1",
    GpsFix => "ldvnav.GpsFix.v1",
    AlignmentSolution => "ldvnav.AlignmentSolution.v2",
    NavSolution => "ldvnav.NavSolution.v1",
    FilterStatus => "ldvnav.FilterStatus.v2",
    Heartbeat => "ldvnav.Heartbeat.v2",
);

/// The value's bytes as they lie in memory (the wire payload).
#[allow(unsafe_code)]
pub fn to_bytes<P: Plain>(v: &P) -> &[u8] {
    // SAFETY: `Plain` types are `#[repr(C)]` with no implicit padding (explicit `reserved`
    // fields; sizes pinned by ldvnav-samples' `layouts_are_pinned`), so all `size_of::<P>()`
    // bytes behind `v` are initialised; the slice borrows `v` and lives no longer.
    unsafe { std::slice::from_raw_parts((v as *const P).cast::<u8>(), size_of::<P>()) }
}

/// A value from its wire bytes, or `None` when the length is not the type's size.
#[allow(unsafe_code)]
pub fn from_bytes<P: Plain>(b: &[u8]) -> Option<P> {
    if b.len() != size_of::<P>() {
        return None;
    }
    // SAFETY: the length is the type's size, `read_unaligned` takes any alignment, and every
    // bit pattern is a valid `Plain` value (integers, floats and byte arrays only).
    Some(unsafe { std::ptr::read_unaligned(b.as_ptr().cast::<P>()) })
}

/// Checks an attachment against the expected payload type and decodes the payload.
pub fn decode<P: Plain>(
    payload: &[u8],
    attachment: Option<&[u8]>,
) -> Result<(P, Attachment), WireError> {
    let a = Attachment::decode(attachment.ok_or(WireError::NoAttachment)?)?;
    if a.type_name != P::TYPE_NAME {
        return Err(WireError::WrongType {
            expected: P::TYPE_NAME,
            got: a.type_name,
        });
    }
    let v = from_bytes::<P>(payload).ok_or(WireError::WrongSize {
        type_name: P::TYPE_NAME,
        expected: size_of::<P>(),
        got: payload.len(),
    })?;
    Ok((v, a))
}

/// Why a received sample was refused (each counted as `refused` of its topic).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum WireError {
    /// The sample has no attachment (not sent by an ldvnav bridge).
    #[error("no attachment (not an ldvnav bridge's sample)")]
    NoAttachment,
    /// The attachment is not the layout of docs/bridge.md.
    #[error("malformed attachment: {0}")]
    Malformed(String),
    /// An attachment layout version this bridge does not know.
    #[error("attachment layout v{0}, this bridge reads v1")]
    Version(u8),
    /// The payload is another type, or another version of the expected one.
    #[error("type {got:?} where {expected:?} is expected")]
    WrongType {
        /// What the key's topic carries here.
        expected: &'static str,
        /// What the sender says it sent.
        got: String,
    },
    /// The payload's length is not its type's size.
    #[error("{type_name} payload of {got} bytes, its size is {expected}")]
    WrongSize {
        /// The type.
        type_name: &'static str,
        /// Its size.
        expected: usize,
        /// The payload's length.
        got: usize,
    },
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn attachment_round_trip_and_offsets() {
        let a = Attachment {
            type_name: "ldvnav.ImuIncrement.v1".into(),
            seq: 0x0102_0304_0506_0708,
            sent_unix_ns: 1_700_000_000_123_456_789,
            source: 0xaabb_ccdd_0011_2233_4455_6677_8899_eeff,
        };
        let b = a.encode();
        assert_eq!(b.len(), ATTACHMENT_HEADER + 22);
        // The offsets docs/bridge.md gives.
        assert_eq!(&b[0..4], b"LDVZ");
        assert_eq!(b[4], 1);
        assert_eq!(u16::from_le_bytes([b[6], b[7]]), 22);
        assert_eq!(u64::from_le_bytes(b[8..16].try_into().unwrap()), a.seq);
        assert_eq!(
            i64::from_le_bytes(b[16..24].try_into().unwrap()),
            a.sent_unix_ns
        );
        assert_eq!(u128::from_le_bytes(b[24..40].try_into().unwrap()), a.source);
        assert_eq!(&b[40..], a.type_name.as_bytes());
        assert_eq!(Attachment::decode(&b), Ok(a));
    }

    #[test]
    fn payload_round_trip_keeps_every_field() {
        let imu = ImuIncrement {
            t_ns: 5_000_000,
            seq: 7,
            interval_ns: 5_000_000,
            dtheta_rad: [1e-5, -2e-5, 3e-5],
            dv_m_per_s: [0.01, 0.02, -0.049],
            status: 3,
            reserved: 0,
        };
        let b = to_bytes(&imu);
        assert_eq!(b.len(), 80);
        // t_ns at 0, seq at 8, dv_z at 64: the documented offsets.
        assert_eq!(u64::from_le_bytes(b[0..8].try_into().unwrap()), 5_000_000);
        assert_eq!(u64::from_le_bytes(b[8..16].try_into().unwrap()), 7);
        assert_eq!(f64::from_le_bytes(b[64..72].try_into().unwrap()), -0.049);
        let att = Attachment {
            type_name: ImuIncrement::TYPE_NAME.into(),
            seq: 7,
            sent_unix_ns: 1,
            source: 2,
        }
        .encode();
        let (back, a) = decode::<ImuIncrement>(b, Some(&att)).unwrap();
        assert_eq!(back, imu);
        assert_eq!(a.seq, 7);
    }

    #[test]
    fn wrong_type_version_size_or_attachment_is_refused() {
        let imu = ImuIncrement::default();
        let b = to_bytes(&imu);
        let att = |name: &str| {
            Attachment {
                type_name: name.into(),
                seq: 0,
                sent_unix_ns: 0,
                source: 0,
            }
            .encode()
        };
        // Another version of the same payload.
        assert!(matches!(
            decode::<ImuIncrement>(b, Some(&att("ldvnav.ImuIncrement.v2"))),
            Err(WireError::WrongType { .. })
        ));
        // Another type on the key.
        assert!(matches!(
            decode::<LdvDoppler>(b, Some(&att("ldvnav.ImuIncrement.v1"))),
            Err(WireError::WrongType { .. })
        ));
        // The right name with a truncated payload.
        assert!(matches!(
            decode::<ImuIncrement>(&b[..72], Some(&att("ldvnav.ImuIncrement.v1"))),
            Err(WireError::WrongSize { got: 72, .. })
        ));
        assert_eq!(
            decode::<ImuIncrement>(b, None),
            Err(WireError::NoAttachment)
        );
        let mut bad = att("ldvnav.ImuIncrement.v1");
        bad[4] = 9;
        assert_eq!(
            decode::<ImuIncrement>(b, Some(&bad)),
            Err(WireError::Version(9))
        );
        bad[0] = b'X';
        assert!(matches!(
            decode::<ImuIncrement>(b, Some(&bad)),
            Err(WireError::Malformed(_))
        ));
        assert!(matches!(
            decode::<ImuIncrement>(b, Some(&bad[..10])),
            Err(WireError::Malformed(_))
        ));
    }

    /// The offsets docs/bridge.md gives to clients in other languages.
    #[test]
    fn documented_offsets() {
        use std::mem::offset_of;
        assert_eq!(offset_of!(NavSolution, lat_rad), 16);
        assert_eq!(offset_of!(NavSolution, vel_enu_m_per_s), 40);
        assert_eq!(offset_of!(NavSolution, q_nb), 64);
        assert_eq!(offset_of!(NavSolution, heading_rad), 112);
        assert_eq!(offset_of!(NavSolution, dr_lat_rad), 120);
        assert_eq!(offset_of!(NavSolution, pos_std_enu_m), 144);
        assert_eq!(offset_of!(NavSolution, accel_bias_m_per_s2), 240);
        assert_eq!(offset_of!(NavSolution, mode), 264);
        assert_eq!(offset_of!(NavSolution, health), 268);
        assert_eq!(size_of::<NavSolution>(), 272);
        assert_eq!(offset_of!(Heartbeat, service_id), 16);
        assert_eq!(offset_of!(Heartbeat, pid), 48);
        assert_eq!(offset_of!(Heartbeat, state), 52);
        assert_eq!(offset_of!(Heartbeat, samples_out), 56);
        assert_eq!(offset_of!(Heartbeat, lost), 72);
        assert_eq!(offset_of!(Heartbeat, imu_gap_s), 88);
        assert_eq!(offset_of!(ImuIncrement, dv_m_per_s), 48);
        assert_eq!(offset_of!(ImuIncrement, status), 72);
        assert_eq!(offset_of!(LdvDoppler, doppler_bwd_hz), 24);
        assert_eq!(offset_of!(LdvDoppler, status), 32);
    }

    /// The names here are the payloads' own iceoryx2 type names (a version bump there must
    /// reach the wire).
    #[test]
    #[allow(unsafe_code)]
    fn type_names_match_the_payloads() {
        fn check<P: Plain + iceoryx2_name::Named>() {
            assert_eq!(P::TYPE_NAME, P::iceoryx2_name());
        }
        check::<ImuIncrement>();
        check::<LdvDoppler>();
        check::<GpsFix>();
        check::<AlignmentSolution>();
        check::<NavSolution>();
        check::<FilterStatus>();
        check::<Heartbeat>();
    }

    mod iceoryx2_name {
        use ldvnav_bus::iceoryx2::prelude::ZeroCopySend;
        pub trait Named {
            fn iceoryx2_name() -> &'static str;
        }
        impl<T: ZeroCopySend> Named for T {
            #[allow(unsafe_code)]
            fn iceoryx2_name() -> &'static str {
                // SAFETY: `type_name` returns the string of `#[type_name]`; it is `unsafe`
                // because implementing it wrongly breaks type identity, not to call it.
                unsafe { <T as ZeroCopySend>::type_name() }
            }
        }
    }
}
