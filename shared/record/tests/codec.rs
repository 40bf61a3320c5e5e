//! CDR codecs: round trips, pinned layout, known bytes, generated schema text.

mod common;

use common::*;
use ldvnav_record::*;
use ldvnav_samples::*;

fn round_trip<T: RecordSample + PartialEq + std::fmt::Debug>(s: T) {
    let mut buf = Vec::new();
    s.encode(&mut buf);
    assert_eq!(buf.len(), T::ENCODED_LEN, "{}", T::TYPE_NAME);
    assert_eq!(T::decode(&buf).expect("decode"), s);
    // A wrong length is an error naming type, expected and actual size.
    let err = T::decode(&buf[..buf.len() - 1]).unwrap_err();
    assert_eq!(
        err,
        DecodeError::WrongLength {
            type_name: T::TYPE_NAME,
            expected: T::ENCODED_LEN,
            actual: T::ENCODED_LEN - 1
        }
    );
    let msg = err.to_string();
    assert!(
        msg.contains(T::TYPE_NAME) && msg.contains(&T::ENCODED_LEN.to_string()),
        "{msg}"
    );
    buf.push(0);
    assert!(T::decode(&buf).is_err());
}

#[test]
fn every_type_round_trips() {
    for i in [0, 1, 7, 123_456] {
        round_trip(imu(i));
        round_trip(ldv(i));
        round_trip(gps(i));
        round_trip(truth(i));
        round_trip(align(i));
        round_trip(nav(i));
        round_trip(filter_status(i));
        round_trip(heartbeat(i));
    }
}

#[test]
fn non_finite_values_survive() {
    let mut s = nav(3);
    s.lat_rad = f64::NAN;
    s.height_m = f64::NEG_INFINITY;
    let mut buf = Vec::new();
    s.encode(&mut buf);
    let back = NavSolution::decode(&buf).unwrap();
    assert!(back.lat_rad.is_nan() && back.height_m == f64::NEG_INFINITY);
}

/// A failure here means the wire layout changed: files written before cannot be read. Bump
/// the type's version and update the numbers deliberately.
#[test]
fn encoded_lengths_are_pinned() {
    assert_eq!(ImuIncrement::ENCODED_LEN, 84);
    assert_eq!(LdvDoppler::ENCODED_LEN, 44);
    assert_eq!(GpsFix::ENCODED_LEN, 100);
    assert_eq!(TruthState::ENCODED_LEN, 164);
    assert_eq!(AlignmentSolution::ENCODED_LEN, 180);
    assert_eq!(NavSolution::ENCODED_LEN, 276);
    assert_eq!(FilterStatus::ENCODED_LEN, 172);
    assert_eq!(Heartbeat::ENCODED_LEN, 100);
    // The structs have no holes and CDR adds no padding: payload = header + struct bytes.
    fn no_padding<T: RecordSample>() {
        assert_eq!(
            T::ENCODED_LEN,
            4 + std::mem::size_of::<T>(),
            "{}",
            T::TYPE_NAME
        );
    }
    no_padding::<ImuIncrement>();
    no_padding::<LdvDoppler>();
    no_padding::<GpsFix>();
    no_padding::<TruthState>();
    no_padding::<AlignmentSolution>();
    no_padding::<NavSolution>();
    no_padding::<FilterStatus>();
    no_padding::<Heartbeat>();
}

#[test]
fn known_byte_sequence() {
    let s = LdvDoppler {
        t_ns: 0x0102_0304_0506_0708,
        seq: 2,
        doppler_fwd_hz: 1.5,
        doppler_bwd_hz: -2.0,
        status: 3,
        reserved: 0,
    };
    let mut buf = Vec::new();
    s.encode(&mut buf);
    #[rustfmt::skip]
    let expected: [u8; 44] = [
        0x00, 0x01, 0x00, 0x00,                         // CDR_LE encapsulation
        0x08, 0x07, 0x06, 0x05, 0x04, 0x03, 0x02, 0x01, // t_ns
        0x02, 0, 0, 0, 0, 0, 0, 0,                      // seq
        0, 0, 0, 0, 0, 0, 0xf8, 0x3f,                   // doppler_fwd_hz = 1.5
        0, 0, 0, 0, 0, 0, 0, 0xc0,                      // doppler_bwd_hz = -2.0
        3, 0, 0, 0,                                     // status
        0, 0, 0, 0,                                     // reserved
    ];
    assert_eq!(buf, expected);
    // Big-endian CDR is refused, not misread.
    let mut be = buf.clone();
    be[1] = 0x00;
    assert!(matches!(
        LdvDoppler::decode(&be),
        Err(DecodeError::Encapsulation { .. })
    ));
}

#[test]
fn heartbeat_service_id_is_a_fixed_octet_array() {
    let h = heartbeat(1);
    let mut buf = Vec::new();
    h.encode(&mut buf);
    assert_eq!(&buf[4 + 16..4 + 16 + 9], b"navfilter");
    assert!(buf[4 + 16 + 9..4 + 48].iter().all(|&b| b == 0));
}

#[test]
fn schema_text_is_generated_from_the_fields() {
    let text = ImuIncrement::schema_text();
    let lines: Vec<&str> = text.lines().filter(|l| !l.starts_with('#')).collect();
    assert_eq!(
        lines,
        [
            "uint64 t_ns",
            "uint64 seq",
            "uint64 interval_ns",
            "float64[3] dtheta_rad",
            "float64[3] dv_m_per_s",
            "uint32 status",
            "uint32 reserved",
        ]
    );
    assert!(Heartbeat::schema_text().contains("uint8[32] service_id\n"));
    for spec in catalogue() {
        assert!(!spec.schema_text.is_empty(), "{}", spec.topic);
    }
    // Every topic is unique and the schema names follow the ROS 2 package/msg/Type form.
    let cat = catalogue();
    let mut topics: Vec<_> = cat.iter().map(|s| s.topic).collect();
    topics.sort();
    topics.dedup();
    assert_eq!(topics.len(), cat.len());
    for s in Stream::ALL {
        let spec = s.spec();
        assert!(
            spec.schema_name.starts_with("ldvnav_msgs/msg/"),
            "{}",
            spec.schema_name
        );
        assert_eq!(
            (spec.schema_encoding, spec.message_encoding),
            ("ros2msg", "cdr")
        );
    }
}

#[allow(unsafe_code)]
fn iox_name<T: iceoryx2::prelude::ZeroCopySend>() -> &'static str {
    // SAFETY: `type_name` only returns the string set by `#[type_name]`; it is unsafe because
    // implementing it wrongly breaks type identity, not because calling it can misbehave.
    unsafe { <T as iceoryx2::prelude::ZeroCopySend>::type_name() }
}

#[test]
fn type_names_match_the_iceoryx2_payload_names() {
    assert_eq!(ImuIncrement::TYPE_NAME, iox_name::<ImuIncrement>());
    assert_eq!(LdvDoppler::TYPE_NAME, iox_name::<LdvDoppler>());
    assert_eq!(GpsFix::TYPE_NAME, iox_name::<GpsFix>());
    assert_eq!(TruthState::TYPE_NAME, iox_name::<TruthState>());
    assert_eq!(
        AlignmentSolution::TYPE_NAME,
        iox_name::<AlignmentSolution>()
    );
    assert_eq!(NavSolution::TYPE_NAME, iox_name::<NavSolution>());
    assert_eq!(FilterStatus::TYPE_NAME, iox_name::<FilterStatus>());
    assert_eq!(Heartbeat::TYPE_NAME, iox_name::<Heartbeat>());
}

#[test]
fn location_fix_uses_foxglove_names_and_degrees() {
    let n = nav(10);
    let fix = LocationFix::from_nav(&n).unwrap();
    let v = serde_json::to_value(&fix).unwrap();
    let obj = v.as_object().unwrap();
    let mut keys: Vec<_> = obj.keys().cloned().collect();
    keys.sort();
    assert_eq!(
        keys,
        [
            "altitude",
            "frame_id",
            "latitude",
            "longitude",
            "position_covariance",
            "position_covariance_type",
            "timestamp"
        ]
    );
    assert!((fix.latitude - n.lat_rad.to_degrees()).abs() < 1e-12);
    assert_eq!(v["timestamp"]["sec"], 0);
    assert_eq!(v["timestamp"]["nsec"], 50_000_000);
    assert_eq!(fix.position_covariance[4], n.pos_std_enu_m[1].powi(2));
    let spec = location_fix_spec();
    assert_eq!(spec.schema_name, "foxglove.LocationFix");
    let schema: serde_json::Value = serde_json::from_str(&spec.schema_text).unwrap();
    let mut props: Vec<_> = schema["properties"]
        .as_object()
        .unwrap()
        .keys()
        .cloned()
        .collect();
    props.sort();
    assert_eq!(props, keys);
    let mut bad = n;
    bad.lat_rad = f64::NAN;
    assert!(LocationFix::from_nav(&bad).is_none());
}

/// A vehicle 100 m north and 50 m east of the origin, level, heading north (q_nb identity: our
/// body y forward is north): Foxglove's forward-left-up arrow must point north.
#[test]
fn pose_is_local_enu_with_a_forward_pointing_arrow() {
    let origin = [0.5, 2.0, 10.0];
    let mut n = nav(7);
    // WGS-84 radii at 0.5 rad latitude (meridian, prime vertical), computed offline, plus h.
    let (rm, rn) = (6_350_089.970 + 10.0, 6_383_049.675 + 10.0);
    n.lat_rad = 0.5 + 100.0 / rm;
    n.lon_rad = 2.0 + 50.0 / (rn * 0.5f64.cos());
    n.height_m = 13.0;
    n.q_nb = [1.0, 0.0, 0.0, 0.0];
    let p = PoseInFrame::from_nav(&n, origin).unwrap();
    assert_eq!(p.frame_id, POSE_FRAME);
    assert!((p.pose.position.x - 50.0).abs() < 1e-3, "{:?}", p.pose);
    assert!((p.pose.position.y - 100.0).abs() < 1e-3, "{:?}", p.pose);
    assert!((p.pose.position.z - 3.0).abs() < 1e-9);
    // Rotate the arrow's x axis by the pose quaternion: it must come out as north (0, 1, 0).
    let q = p.pose.orientation;
    let x_axis = [
        1.0 - 2.0 * (q.y * q.y + q.z * q.z),
        2.0 * (q.x * q.y + q.w * q.z),
        2.0 * (q.x * q.z - q.w * q.y),
    ];
    for (got, want) in x_axis.iter().zip([0.0, 1.0, 0.0]) {
        assert!((got - want).abs() < 1e-12, "{x_axis:?}");
    }
    // Heading east: yaw ψ = −90° about up, so q_nb = [cos(−45°), 0, 0, sin(−45°)].
    let h = std::f64::consts::FRAC_1_SQRT_2;
    n.q_nb = [h, 0.0, 0.0, -h];
    let q = PoseInFrame::from_nav(&n, origin).unwrap().pose.orientation;
    assert!((q.w - 1.0).abs() < 1e-12 && q.z.abs() < 1e-12, "{q:?}");

    let v = serde_json::to_value(&p).unwrap();
    assert_eq!(v["timestamp"]["nsec"], 35_000_000);
    for key in ["x", "y", "z", "w"] {
        assert!(v["pose"]["orientation"][key].is_number(), "{key}");
    }
    let spec = pose_spec();
    assert_eq!(spec.schema_name, "foxglove.PoseInFrame");
    let schema: serde_json::Value = serde_json::from_str(&spec.schema_text).unwrap();
    let props = &schema["properties"]["pose"]["properties"];
    assert_eq!(
        props["orientation"]["properties"]
            .as_object()
            .unwrap()
            .len(),
        4
    );
    n.q_nb[0] = f64::INFINITY;
    assert!(PoseInFrame::from_nav(&n, origin).is_none());
}

#[test]
fn json_view_names_every_field_with_its_value() {
    let s = gps(3);
    let v = s.to_json();
    assert_eq!(v["seq"], 3);
    assert_eq!(v["t_ns"], s.t_ns);
    assert_eq!(v["lat_rad"].as_f64(), Some(s.lat_rad));
    assert_eq!(v["pos_std_enu_m"][2].as_f64(), Some(s.pos_std_enu_m[2]));
    assert_eq!(v["num_sats"], s.num_sats);
    assert_eq!(v.as_object().unwrap().len(), GpsFix::FIELDS.len());
    let h = heartbeat(1).to_json();
    assert_eq!(h["service_id"][0], u64::from(b'n'));
    let mut bad = imu(1);
    bad.dtheta_rad[1] = f64::NAN;
    assert_eq!(bad.to_json()["dtheta_rad"][1], "nan");
}
