//! ldvnav device acquisition, the part without IPC, files or clocks: the LDV frequency
//! counter's and the IMU's binary frames ([`frame`], byte tables in docs/devices.md), the
//! incremental stream parser that finds frames in any byte stream ([`parser`]), the
//! Xsens MTi MTData2 message as a second IMU format ([`xsens`]), and the device
//! clock synchronisation ([`sync`]). The acquisition services (ldvnav-service's `device`
//! source) and the emulator (`ldvnav emulate`) are built on it.

pub mod frame;
pub mod parser;
pub mod sync;
pub mod xsens;

pub use frame::{
    BeamCount, DeviceKind, Frame, ImuAccumulator, ImuDelta, ImuDifferencer, ImuFrame, LdvFrame,
    beam_frequency_hz, count_beam, encode_imu, encode_ldv,
};
pub use parser::{Parsed, ParserStats, StreamParser};
pub use sync::{ClockSync, SyncConfig, SyncStatus};
pub use xsens::{AxisMap, XsensFrame, XsensIncrements, XsensParser, XsensSample, XsensStats};
