"""rmw_zenoh's names: key expressions, RIHS01 type hashes, liveliness tokens and attachments,
checked against the examples of rmw_zenoh's docs/design.md and the hashes ROS 2 (Jazzy)
publishes for standard messages."""

from __future__ import annotations

import struct

import pytest

from vo_mrcl.ros2_keys import (
    Attachment,
    Node,
    Qos,
    dds_type_name,
    definitions_of_schema,
    gid_of,
    mangle,
    topic_key,
    type_description,
    type_hash,
)

STRING = {"std_msgs/String": "string data\n"}
STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
STRING_DDS = "std_msgs::msg::dds_::String_"

# The hashes ROS 2 puts in its keys for these standard messages (as seen on rmw_zenoh).
KNOWN_HASHES = {
    "geometry_msgs/msg/Twist":
        "9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a",
    "tf2_msgs/msg/TFMessage":
        "e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087",
    "nav_msgs/msg/Odometry":
        "3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0",
    "geometry_msgs/msg/PoseWithCovarianceStamped":
        "26432f9803e43727d3c8f668d1fdb3c630f548af631e2f4e31382371bfea3b6e",
    "nav_msgs/msg/Path":
        "1957a5bb3cee5da65c4e52e52b65a93df227efce4c20f8458b36e73066ca334b",
    "sensor_msgs/msg/Image":
        "d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47",
    "sensor_msgs/msg/CompressedImage":
        "15640771531571185e2efc8a100baf923961a4d15d5569652e6cb6691e8e371a",
    "diagnostic_msgs/msg/DiagnosticArray":
        "5a8a36efb05fb25070fa0fb3810290c0e6cd4862b54a8fb975a1ee8dc55a333e",
}


def test_string_hash_is_the_design_documents():
    assert type_hash("std_msgs/msg/String", STRING) == STRING_HASH


@pytest.mark.parametrize("ros_type", sorted(KNOWN_HASHES))
def test_standard_message_hashes_match_ros2(ros_type: str):
    assert type_hash(ros_type) == "RIHS01_" + KNOWN_HASHES[ros_type]


def test_hash_of_an_embedded_schema_is_the_hash_of_its_definitions():
    from vo_mrcl.schemas import schema_text

    for short in ("nav_msgs/Odometry", "tf2_msgs/TFMessage", "vo_mrcl_msgs/LedObservation"):
        ros_type = short.replace("/", "/msg/")
        embedded = definitions_of_schema(ros_type, schema_text(short))
        assert type_hash(ros_type, embedded) == type_hash(ros_type)
    with pytest.raises(ValueError, match="MSG"):
        definitions_of_schema("a/msg/B", "int32 x\n" + "=" * 80 + "\nint32 y\n")


def test_led_hash_follows_its_definition():
    from vo_mrcl.schemas import DEFINITIONS

    ours = type_hash("vo_mrcl_msgs/msg/LedObservation")
    assert ours.startswith("RIHS01_") and len(ours) == 7 + 64
    changed = dict(DEFINITIONS)
    changed["vo_mrcl_msgs/LedObservation"] = DEFINITIONS["vo_mrcl_msgs/LedObservation"].replace(
        "float64 radius", "float32 radius")
    assert type_hash("vo_mrcl_msgs/msg/LedObservation", changed) != ours
    # Comments, default values and constants are not part of the hash.
    commented = {"std_msgs/String": "# a comment\nint32 KIND=3\nstring data 'x'  # text\n"}
    assert type_hash("std_msgs/msg/String", commented) == STRING_HASH


def test_field_types_of_arrays_sequences_and_nesting():
    desc = type_description("nav_msgs/Odometry")
    names = [d["type_name"] for d in desc["referenced_type_descriptions"]]
    assert names == sorted(names) and "builtin_interfaces/msg/Time" in names
    pose_cov = next(d for d in desc["referenced_type_descriptions"]
                    if d["type_name"] == "geometry_msgs/msg/PoseWithCovariance")
    cov = pose_cov["fields"][1]
    assert cov == {"name": "covariance", "type": {"type_id": 11 + 48, "capacity": 36,
                                                  "string_capacity": 0, "nested_type_name": ""}}
    bounded = type_description("x/Y", {"x/Y": "string<=8[<=3] a\nuint8[] b\n"})
    a, b = bounded["type_description"]["fields"]
    assert a["type"] == {"type_id": 21 + 96, "capacity": 3, "string_capacity": 8,
                         "nested_type_name": ""}
    assert b["type"]["type_id"] == 3 + 144


def test_topic_keys_of_the_design_document():
    assert dds_type_name("std_msgs/msg/String") == STRING_DDS
    assert topic_key("chatter", "std_msgs/msg/String", 0, STRING) == \
        f"0/chatter/{STRING_DDS}/{STRING_HASH}"
    assert topic_key("/robot1/chatter", "std_msgs/msg/String", 0, STRING) == \
        f"0/robot1/chatter/{STRING_DDS}/{STRING_HASH}"
    assert topic_key("/robot1/odom", "nav_msgs/Odometry", 3).startswith(
        "3/robot1/odom/nav_msgs::msg::dds_::Odometry_/RIHS01_3cc97dc7")


def test_liveliness_tokens_of_the_design_document():
    listener = Node("aac3178e146ba6f1fc6e6a4085e77f21", "listener", domain_id=2)
    assert listener.token() == "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"
    assert listener.endpoint_token("MS", 10, "/chatter", "std_msgs/msg/String", Qos(10),
                                   STRING) == (
        "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/10/MS/%/%/listener/%chatter/"
        f"{STRING_DDS}/{STRING_HASH}/::,10:,:,:,,")
    talker = Node("8b20917502ee955ac4476e0266340d5c", "talker", domain_id=2)
    assert talker.endpoint_token("MP", 10, "/chatter", "std_msgs/msg/String", Qos(7),
                                 STRING) == (
        "@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/"
        f"{STRING_DDS}/{STRING_HASH}/::,7:,:,:,,")
    with pytest.raises(ValueError, match="MP, MS"):
        talker.endpoint_token("XX", 1, "/chatter", "std_msgs/msg/String", Qos(), STRING)


def test_namespaces_and_qos_in_tokens():
    assert mangle("/robot1/odom") == "%robot1%odom" and mangle("") == "%"
    node = Node("ab", "vo_mrcl_live", namespace="/fleet")
    assert node.token() == "@ros2_lv/0/ab/0/0/NN/%/%fleet/vo_mrcl_live"
    # A transient-local publisher with depth 1, as ROS 2 writes /tf_static's.
    assert Qos(1, durability=1).key() == ":1:,1:,:,:,,"
    assert Qos(5, reliability=2).key() == "2::,5:,:,:,,"


def test_attachment_layout_and_round_trip():
    gid = bytes(range(16))
    data = Attachment(7, 1_700_000_000_123_456_789, gid).encode()
    assert len(data) == 33
    assert struct.unpack_from("<q", data, 0)[0] == 7
    assert struct.unpack_from("<q", data, 8)[0] == 1_700_000_000_123_456_789
    assert data[16] == 16 and data[17:] == gid
    assert Attachment.decode(data) == Attachment(7, 1_700_000_000_123_456_789, gid)
    with pytest.raises(ValueError, match="33"):
        Attachment.decode(data[:-1])
    with pytest.raises(ValueError, match="GID length"):
        Attachment.decode(data[:16] + b"\x08" + data[17:])
    with pytest.raises(ValueError, match="16 bytes"):
        Attachment(1, 2, b"short").encode()


def test_gids_differ_by_session_and_entity():
    gids = {gid_of("aa", 1), gid_of("aa", 2), gid_of("bb", 1)}
    assert len(gids) == 3 and all(len(g) == 16 for g in gids)
