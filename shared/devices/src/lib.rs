//! ldvnav device acquisition, the part without IPC, files or clocks: the LDV frequency
//! counter's and the IMU's binary frames ([`frame`], byte tables in docs/devices.md), the
//! incremental stream parser that finds frames in any byte stream ([`parser`]), and the device
//! clock synchronisation ([`sync`]). The acquisition services (ldvnav-service's `device`
//! source) and the emulator (`ldvnav emulate`) are built on it.

pub mod frame;
pub mod parser;
pub mod sync;

pub use frame::{
    BeamCount, DeviceKind, Frame, ImuAccumulator, ImuDelta, ImuDifferencer, ImuFrame, LdvFrame,
    beam_frequency_hz, count_beam, encode_imu, encode_ldv,
};
pub use parser::{Parsed, ParserStats, StreamParser};
pub use sync::{ClockSync, SyncConfig, SyncStatus};
