use super::*;
use proptest::prelude::*;

fn stamp() -> Stamp {
    Stamp::new(3, 7, 11)
}

fn sonar() -> SonarFrame {
    SonarFrame {
        stamp: stamp(),
        origin: [0.0, 1.2, 6.0],
        detections: vec![Detection {
            track: 4,
            center: [1.0, 8.5, 6.0],
            half_extents: [0.5; 3],
        }],
    }
}

fn every_message_encoded() -> Vec<(&'static str, Vec<u8>)> {
    vec![
        (
            "control-batch",
            encode(&Batch::new(vec![Control {
                stamp: stamp(),
                kind: ControlKind::Reset,
                seed: 99,
            }])),
        ),
        (
            "action-batch",
            encode(&Batch::new(vec![ActionMsg {
                stamp: stamp(),
                action: 5,
            }])),
        ),
        (
            "pose-batch",
            encode(&Batch::new(vec![
                Pose {
                    stamp: stamp(),
                    lattice: [0, 5, 30],
                    position: [0.0, 1.0, 6.0],
                    last_action: Some(2),
                },
                Pose {
                    stamp: stamp(),
                    lattice: [-1, 0, 30],
                    position: [-0.2, 0.0, 6.0],
                    last_action: None,
                },
            ])),
        ),
        (
            "truth-batch",
            encode(&Batch::new(vec![ObstacleTruth {
                stamp: stamp(),
                obstacles: vec![ObstacleState {
                    id: 0,
                    center: [1.0, 2.0, 3.0],
                    half_extents: [0.5, 0.5, 7.0],
                    velocity: [0.1, 0.0, 0.0],
                }],
            }])),
        ),
        ("sonar-batch", encode(&Batch::new(vec![sonar()]))),
        (
            "tracks-batch",
            encode(&Batch::new(vec![Tracks {
                stamp: stamp(),
                tracks: vec![TrackEstimate {
                    id: 4,
                    position: [1.0, 8.5, 6.0],
                    velocity: [0.0, -0.1, 0.0],
                    half_extents: [0.5; 3],
                    position_var: 0.004,
                    velocity_var: 0.0003,
                    frames_since_seen: 2,
                }],
            }])),
        ),
        (
            "cpm-batch",
            encode(&Batch::new(vec![CpmRatings {
                stamp: stamp(),
                ratings: vec![TrackRating {
                    track: 4,
                    g: 12.5,
                    rating: Rating::C,
                    velocity: [0.0, -0.1, 0.0],
                }],
                action_g: Some([31.4, 31.4, 12.5, 31.4, 20.0, 25.0]),
            }])),
        ),
        (
            "reward-batch",
            encode(&Batch::new(vec![RewardMsg {
                stamp: stamp(),
                r1: 3.0,
                r2: -10.0,
                r3: 0.0,
                total: -7.0,
                outcome: Outcome::OutOfBounds,
                dist_end: 12.0,
            }])),
        ),
        (
            "obs-batch",
            encode(&Batch::new(vec![ObservationMsg {
                stamp: stamp(),
                mode: ObsMode::Rich,
                values: vec![0.5, -0.25, 1.0],
                action_mask: 0b101101,
            }])),
        ),
    ]
}

fn cddl_for(rule: &str) -> String {
    format!("root = {rule}\n{}", include_str!("../schema.cddl"))
}

#[test]
fn every_message_matches_the_published_cddl() {
    for (rule, bytes) in every_message_encoded() {
        cddl::validate_cbor_from_slice(&cddl_for(rule), &bytes, None)
            .unwrap_or_else(|e| panic!("{rule} does not match schema.cddl: {e}"));
    }
}

#[test]
fn cddl_rejects_a_message_of_the_wrong_shape() {
    let bytes = encode(&Batch::new(vec![ActionMsg {
        stamp: stamp(),
        action: 1,
    }]));
    assert!(cddl::validate_cbor_from_slice(&cddl_for("sonar-batch"), &bytes, None).is_err());
    let bad_action = encode(&Batch::new(vec![ActionMsg {
        stamp: stamp(),
        action: 9,
    }]));
    assert!(cddl::validate_cbor_from_slice(&cddl_for("action-batch"), &bad_action, None).is_err());
}

/// `{"v":1,"items":[{"stamp":{"env":0,"episode":1,"tick":2},"action":2}]}`, written byte by byte
/// from schema.cddl, as a non-Rust peer would produce it.
const ACTION_VECTOR: &[u8] = &[
    0xa2, 0x61, b'v', 0x01, 0x65, b'i', b't', b'e', b'm', b's', 0x81, 0xa2, 0x65, b's', b't', b'a',
    b'm', b'p', 0xa3, 0x63, b'e', b'n', b'v', 0x00, 0x67, b'e', b'p', b'i', b's', b'o', b'd', b'e',
    0x01, 0x64, b't', b'i', b'c', b'k', 0x02, 0x66, b'a', b'c', b't', b'i', b'o', b'n', 0x02,
];

#[test]
fn hand_written_vector_decodes_and_reencodes_byte_for_byte() {
    let batch: Batch<ActionMsg> = decode(ACTION_VECTOR).unwrap();
    assert_eq!(
        batch.items,
        vec![ActionMsg {
            stamp: Stamp::new(0, 1, 2),
            action: 2
        }]
    );
    assert_eq!(encode(&batch), ACTION_VECTOR);
}

#[test]
fn foreign_float_widths_and_key_order_are_accepted() {
    // A sonar frame as a Python driver may send it: keys reordered, half- and single-precision
    // floats, an unknown extra key.
    let mut b = vec![0xa2, 0x65, b'i', b't', b'e', b'm', b's', 0x81];
    b.extend([0xa4, 0x6a]);
    b.extend(b"detections");
    b.extend([0x81, 0xa3, 0x65]);
    b.extend(b"track");
    b.push(0x07);
    b.push(0x66);
    b.extend(b"center");
    b.extend([
        0x83, 0xf9, 0x3c, 0x00, 0xfa, 0x41, 0x08, 0x00, 0x00, 0xf9, 0x46, 0x00,
    ]); // 1.0, 8.5, 6.0
    b.push(0x6c);
    b.extend(b"half_extents");
    b.extend([0x83, 0xf9, 0x38, 0x00, 0xf9, 0x38, 0x00, 0xf9, 0x38, 0x00]); // 0.5 x3
    b.push(0x66);
    b.extend(b"origin");
    b.extend([0x83, 0xf9, 0x00, 0x00, 0xf9, 0x00, 0x00, 0xf9, 0x46, 0x00]);
    b.push(0x65);
    b.extend(b"stamp");
    b.extend([0xa3, 0x63, b'e', b'n', b'v', 0x00, 0x67]);
    b.extend(b"episode");
    b.push(0x01);
    b.push(0x64);
    b.extend(b"tick");
    b.push(0x02);
    b.extend([0x64, b'n', b'o', b't', b'e', 0x61, b'x']); // unknown key "note": "x"
    b.extend([0x61, b'v', 0x01]);
    let frame = &decode::<SonarFrame>(&b).unwrap().items[0];
    assert_eq!(frame.detections[0].center, [1.0, 8.5, 6.0]);
    assert_eq!(frame.detections[0].track, 7);
    assert_eq!(frame.origin, [0.0, 0.0, 6.0]);
}

#[test]
fn every_message_round_trips() {
    let b = Batch::new(vec![sonar(), sonar()]);
    assert_eq!(decode::<SonarFrame>(&encode(&b)).unwrap(), b);
    for (rule, bytes) in every_message_encoded() {
        let ok = match rule {
            "control-batch" => decode::<Control>(&bytes).is_ok(),
            "action-batch" => decode::<ActionMsg>(&bytes).is_ok(),
            "pose-batch" => decode::<Pose>(&bytes).is_ok(),
            "truth-batch" => decode::<ObstacleTruth>(&bytes).is_ok(),
            "sonar-batch" => decode::<SonarFrame>(&bytes).is_ok(),
            "tracks-batch" => decode::<Tracks>(&bytes).is_ok(),
            "cpm-batch" => decode::<CpmRatings>(&bytes).is_ok(),
            "reward-batch" => decode::<RewardMsg>(&bytes).is_ok(),
            "obs-batch" => decode::<ObservationMsg>(&bytes).is_ok(),
            _ => unreachable!(),
        };
        assert!(ok, "{rule} failed to decode");
    }
}

#[test]
fn truncated_input_is_a_truncation_error() {
    let bytes = encode(&Batch::new(vec![sonar()]));
    for cut in [1, bytes.len() / 2, bytes.len() - 1] {
        match decode::<SonarFrame>(&bytes[..cut]) {
            Err(DecodeError::Truncated(_)) => {}
            other => panic!("cut at {cut}: expected Truncated, got {other:?}"),
        }
    }
    assert!(matches!(
        decode::<SonarFrame>(&[]),
        Err(DecodeError::Truncated(_))
    ));
}

#[test]
fn garbage_and_wrong_types_are_malformed() {
    assert!(matches!(
        decode::<SonarFrame>(b"hello world"),
        Err(DecodeError::Malformed(_))
    ));
    let action = encode(&Batch::new(vec![ActionMsg {
        stamp: stamp(),
        action: 1,
    }]));
    assert!(matches!(
        decode::<SonarFrame>(&action),
        Err(DecodeError::Malformed(_))
    ));
}

#[test]
fn wrong_version_is_reported_with_both_versions() {
    let mut b = Batch::new(vec![ActionMsg {
        stamp: stamp(),
        action: 1,
    }]);
    b.v = 2;
    let e = decode::<ActionMsg>(&encode(&b)).unwrap_err();
    assert_eq!(
        e,
        DecodeError::WrongVersion {
            found: 2,
            expected: SCHEMA_VERSION
        }
    );
    assert!(e.to_string().contains("version 2"));
}

#[test]
fn non_finite_and_out_of_range_fields_are_rejected() {
    let mut f = sonar();
    f.detections[0].center[1] = f64::NAN;
    assert_eq!(
        decode::<SonarFrame>(&encode(&Batch::new(vec![f]))).unwrap_err(),
        DecodeError::NonFinite {
            field: "detections.center"
        }
    );
    let mut f = sonar();
    f.detections[0].half_extents[0] = -1.0;
    assert!(matches!(
        decode::<SonarFrame>(&encode(&Batch::new(vec![f]))),
        Err(DecodeError::OutOfRange {
            field: "detections.half_extents",
            ..
        })
    ));
    let a = Batch::new(vec![ActionMsg {
        stamp: stamp(),
        action: 6,
    }]);
    assert!(matches!(
        decode::<ActionMsg>(&encode(&a)),
        Err(DecodeError::OutOfRange {
            field: "action",
            ..
        })
    ));
    let o = Batch::new(vec![ObservationMsg {
        stamp: stamp(),
        mode: ObsMode::Paper,
        values: vec![f32::INFINITY],
        action_mask: 63,
    }]);
    assert_eq!(
        decode::<ObservationMsg>(&encode(&o)).unwrap_err(),
        DecodeError::NonFinite { field: "values" }
    );
}

#[test]
fn every_kind_is_one_type_on_its_channel_and_any_batches_round_trip() {
    let mut channels: Vec<&str> = MessageKind::ALL
        .iter()
        .map(|k| k.default_channel())
        .collect();
    channels.sort_unstable();
    let mut all = keys::CHANNELS.to_vec();
    all.sort_unstable();
    assert_eq!(channels, all, "one kind per documented channel");
    let frames = vec![sonar().into_any(), sonar().into_any()];
    let bytes = encode_any(MessageKind::Frame, &frames).unwrap();
    assert_eq!(bytes, encode(&Batch::new(vec![sonar(), sonar()])));
    assert_eq!(decode_any(MessageKind::Frame, &bytes).unwrap(), frames);
    // A message of another type in the batch is an error, not a silent drop.
    let mixed = vec![
        sonar().into_any(),
        ActionMsg {
            stamp: stamp(),
            action: 1,
        }
        .into_any(),
    ];
    assert!(encode_any(MessageKind::Frame, &mixed).is_err());
    assert!(decode_any(MessageKind::Pose, &bytes).is_err());
    assert_eq!(SonarFrame::from_any(&frames[0]), Some(&sonar()));
    assert_eq!(Pose::from_any(&frames[0]), None);
    let moved = sonar().with_stamp(Stamp::new(1, 2, 3));
    assert_eq!(moved.stamp, Stamp::new(1, 2, 3));
    assert_eq!(moved.detections, sonar().detections);
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 20_000, ..ProptestConfig::default() })]

    #[test]
    fn decoding_arbitrary_bytes_never_panics(bytes in proptest::collection::vec(any::<u8>(), 0..256)) {
        let _ = decode::<SonarFrame>(&bytes);
        let _ = decode::<ActionMsg>(&bytes);
        let _ = decode::<CpmRatings>(&bytes);
    }

    #[test]
    fn mutating_a_valid_message_never_panics(pos in 0usize..200, byte in any::<u8>(), cut in 0usize..200) {
        let mut bytes = encode(&Batch::new(vec![sonar(), sonar()]));
        let n = bytes.len();
        bytes[pos % n] = byte;
        bytes.truncate(n - cut % n);
        if let Ok(b) = decode::<SonarFrame>(&bytes) {
            for f in &b.items { prop_assert!(f.validate().is_ok()); }
        }
    }

    #[test]
    fn sonar_frames_round_trip(track in any::<u32>(), c in proptest::array::uniform3(-1e6f64..1e6), tick in any::<u32>()) {
        let b = Batch::new(vec![SonarFrame {
            stamp: Stamp::new(1, 2, tick),
            origin: c,
            detections: vec![Detection { track, center: c, half_extents: [0.5, 1.0, 2.0] }],
        }]);
        prop_assert_eq!(decode::<SonarFrame>(&encode(&b)).unwrap(), b);
    }
}

/// Decodes CBOR `bytes` as `T`, re-encodes the batch compactly and decodes that: same batch.
fn compact_round_trip<T: Message + PartialEq + std::fmt::Debug>(bytes: &[u8]) -> Vec<u8> {
    let b = decode::<T>(bytes).unwrap();
    let c = encode_compact(&b);
    assert!(compact::is_compact(&c));
    assert_eq!(decode::<T>(&c).unwrap(), b);
    c
}

fn every_message_compact() -> Vec<(&'static str, Vec<u8>)> {
    every_message_encoded()
        .into_iter()
        .map(|(rule, bytes)| {
            let c = match rule {
                "control-batch" => compact_round_trip::<Control>(&bytes),
                "action-batch" => compact_round_trip::<ActionMsg>(&bytes),
                "pose-batch" => compact_round_trip::<Pose>(&bytes),
                "truth-batch" => compact_round_trip::<ObstacleTruth>(&bytes),
                "sonar-batch" => compact_round_trip::<SonarFrame>(&bytes),
                "tracks-batch" => compact_round_trip::<Tracks>(&bytes),
                "cpm-batch" => compact_round_trip::<CpmRatings>(&bytes),
                "reward-batch" => compact_round_trip::<RewardMsg>(&bytes),
                "obs-batch" => compact_round_trip::<ObservationMsg>(&bytes),
                _ => unreachable!(),
            };
            (rule, c)
        })
        .collect()
}

#[test]
fn every_message_round_trips_compactly() {
    assert_eq!(every_message_compact().len(), 9);
    // Floats keep every bit, including the sign of zero and subnormals.
    let mut f = sonar();
    f.origin = [-0.0, f64::MIN_POSITIVE / 4.0, 1e300];
    let b = Batch::new(vec![f.clone(), f]);
    let back = decode::<SonarFrame>(&encode_compact(&b)).unwrap();
    for (x, y) in back.items[0].origin.iter().zip(b.items[0].origin) {
        assert_eq!(x.to_bits(), y.to_bits());
    }
}

#[test]
fn compact_truncated_wrong_version_bad_fields_and_trailing_bytes_are_rejected() {
    for (rule, c) in every_message_compact() {
        for cut in 1..c.len() {
            let e = match rule {
                "control-batch" => decode::<Control>(&c[..cut]).err(),
                "action-batch" => decode::<ActionMsg>(&c[..cut]).err(),
                "pose-batch" => decode::<Pose>(&c[..cut]).err(),
                "truth-batch" => decode::<ObstacleTruth>(&c[..cut]).err(),
                "sonar-batch" => decode::<SonarFrame>(&c[..cut]).err(),
                "tracks-batch" => decode::<Tracks>(&c[..cut]).err(),
                "cpm-batch" => decode::<CpmRatings>(&c[..cut]).err(),
                "reward-batch" => decode::<RewardMsg>(&c[..cut]).err(),
                "obs-batch" => decode::<ObservationMsg>(&c[..cut]).err(),
                _ => unreachable!(),
            };
            // A cut inside the magic is garbage CBOR; after it, a truncation.
            match e {
                Some(DecodeError::Truncated(_)) => {}
                Some(DecodeError::Malformed(_)) if cut < compact::MAGIC.len() => {}
                other => panic!("{rule} cut at {cut}: {other:?}"),
            }
        }
    }
    let mut b = Batch::new(vec![sonar()]);
    b.v = 7;
    assert_eq!(
        decode::<SonarFrame>(&encode_compact(&b)).unwrap_err(),
        DecodeError::WrongVersion {
            found: 7,
            expected: SCHEMA_VERSION
        }
    );
    let mut f = sonar();
    f.detections[0].center[2] = f64::NAN;
    assert_eq!(
        decode::<SonarFrame>(&encode_compact(&Batch::new(vec![f]))).unwrap_err(),
        DecodeError::NonFinite {
            field: "detections.center"
        }
    );
    let a = Batch::new(vec![ActionMsg {
        stamp: stamp(),
        action: 6,
    }]);
    assert!(matches!(
        decode::<ActionMsg>(&encode_compact(&a)),
        Err(DecodeError::OutOfRange {
            field: "action",
            ..
        })
    ));
    let mut c = encode_compact(&Batch::new(vec![sonar()]));
    c.push(0);
    assert!(matches!(
        decode::<SonarFrame>(&c),
        Err(DecodeError::Malformed(_))
    ));
    // An unknown enum value (the rating of a CPM batch), and a huge claimed count.
    let r = Batch::new(vec![CpmRatings {
        stamp: stamp(),
        ratings: vec![TrackRating {
            track: 1,
            g: 1.0,
            rating: Rating::A,
            velocity: [0.0; 3],
        }],
        action_g: None,
    }]);
    let mut c = encode_compact(&r);
    let rating_at = compact::MAGIC.len() + 2 + 4 + 16 + 4 + 4 + 8;
    assert_eq!(c[rating_at], 0);
    c[rating_at] = 9;
    assert!(matches!(
        decode::<CpmRatings>(&c),
        Err(DecodeError::Malformed(_))
    ));
    let mut c = encode_compact(&r);
    c[compact::MAGIC.len() + 2..compact::MAGIC.len() + 6].copy_from_slice(&u32::MAX.to_le_bytes());
    assert!(matches!(
        decode::<CpmRatings>(&c),
        Err(DecodeError::Truncated(_))
    ));
    // Garbage that merely starts with the CBOR break code is garbage CBOR.
    assert!(matches!(
        decode::<ActionMsg>(&[0xff, 0x00, 0x13, 0x37]),
        Err(DecodeError::Malformed(_))
    ));
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 20_000, ..ProptestConfig::default() })]

    #[test]
    fn decoding_arbitrary_compact_bytes_never_panics(bytes in proptest::collection::vec(any::<u8>(), 0..256)) {
        let mut c = compact::MAGIC.to_vec();
        c.extend_from_slice(&SCHEMA_VERSION.to_le_bytes());
        c.extend_from_slice(&bytes);
        let _ = decode::<SonarFrame>(&c);
        let _ = decode::<ObstacleTruth>(&c);
        let _ = decode::<CpmRatings>(&c);
        let _ = decode::<ObservationMsg>(&c);
        let _ = decode::<Pose>(&c);
    }

    #[test]
    fn mutating_a_valid_compact_message_never_panics(pos in 0usize..200, byte in any::<u8>(), cut in 0usize..200) {
        let mut bytes = encode_compact(&Batch::new(vec![sonar(), sonar()]));
        let n = bytes.len();
        bytes[pos % n] = byte;
        bytes.truncate(n - cut % n);
        if let Ok(b) = decode::<SonarFrame>(&bytes) {
            for f in &b.items { prop_assert!(f.validate().is_ok()); }
        }
    }
}
