"""Explicit limits and constants of protocol version 4.

Limits exist so that a hostile or corrupted packet can never make a reader allocate unbounded memory:
every count and size declared on the wire is checked against these *before* anything is allocated.
Exceeding one raises :class:`protocol.errors.LimitExceeded`.
"""

from __future__ import annotations

from typing import Final

__all__ = [
    "ALLOWED_ARRAY_DTYPES",
    "ATLAS_LINK",
    "AXIS_UNIT_TOL",
    "CONTROL_COMMANDS",
    "HEADER_SIZE",
    "MAGIC",
    "MAX_CODEC_LEN",
    "MAX_LINKS",
    "MAX_LINK_NAME_LEN",
    "MAX_LINK_SIZE_M",
    "MAX_MAPS",
    "MAX_MAP_BYTES",
    "MAX_MAP_CELLS",
    "MAX_MAP_DIM",
    "MAX_PACKET_BYTES",
    "MAX_POINTS",
    "MAX_SITE_LEN",
    "MAX_STATS_KEYS",
    "MAX_STATS_KEY_LEN",
    "NORMAL_UNIT_TOL",
    "PROTOCOL_VERSION",
    "READABLE_VERSIONS",
    "RESIDUAL_CHANNELS",
    "RESIDUAL_DTYPES",
    "STREAM_MAGIC",
    "U32_MAX",
    "U64_MAX",
]

#: Packet magic: the first 4 bytes of every packet.
MAGIC: Final = b"SKC\0"
#: Wire protocol version written in every header (u16 little-endian).
#: 3: the residual map channel "offset"; 4: a CaptureFrame's images travel after its msgpack body,
#: and a residual map may hold every link's grid (ATLAS_LINK); 5: a RigInfo may come without an
#: initial skeleton (the encoder estimates one); 6: inter-frame residuals (a FramePacket flagged
#: DELTA holds its maps as changes to the frame before it) and the control "request_keyframe".
PROTOCOL_VERSION: Final = 6
#: Versions a reader decodes. Versions 4 and 5 are version 6's bytes without its delta frames (only a
#: RigInfo's skeleton may be empty since 5), so this reader still reads their packets and .skc
#: streams; older ones are refused.
READABLE_VERSIONS: Final = (4, 5, 6)
#: magic (4) + version u16 (2) + kind u8 (1) + reserved u8 (1).
HEADER_SIZE: Final = 8
#: File magic of a ``.skc`` stream file.
STREAM_MAGIC: Final = b"SKCSTRM1"

U32_MAX: Final = 2**32 - 1
U64_MAX: Final = 2**64 - 1

MAX_PACKET_BYTES: Final = 64 * 1024 * 1024
MAX_LINKS: Final = 64
#: ResidualMap.link of a map holding every link's grid at once (an atlas, new in version 4), laid out
#: as both ends derive it from the shared model (skelcomp_core.codec.residuals.GridTable).
ATLAS_LINK: Final = 255
MAX_POINTS: Final = 500_000
MAX_MAPS: Final = 256
MAX_MAP_BYTES: Final = 16 * 1024 * 1024
#: Each residual grid dimension is in 1..MAX_MAP_DIM.
MAX_MAP_DIM: Final = 4096
#: height * width of a residual grid.
MAX_MAP_CELLS: Final = 4 * 1024 * 1024
MAX_SITE_LEN: Final = 64
MAX_LINK_NAME_LEN: Final = 64
#: Largest link length and radius, metres: the span of the model's quantized points (+-8 m).
MAX_LINK_SIZE_M: Final = 16.0
MAX_CODEC_LEN: Final = 16
MAX_STATS_KEYS: Final = 64
MAX_STATS_KEY_LEN: Final = 64

#: | |v| - 1 | tolerance for float64 joint axes.
AXIS_UNIT_TOL: Final = 1e-6
#: | |n| - 1 | tolerance for float32 point normals (float32 rounding plus upstream renormalisation).
NORMAL_UNIT_TOL: Final = 1e-3

#: dtypes an array may declare on the wire.  Anything else (notably ``|O`` object arrays) is rejected
#: before numpy sees the bytes; only little-endian or byte-order-free types so the wire is canonical.
ALLOWED_ARRAY_DTYPES: Final = frozenset({"|u1", "|i1", "<u2", "<i2", "<u4", "<i4", "<f4", "<f8"})
#: dtypes a residual map may declare for its (decoded) grid.
RESIDUAL_DTYPES: Final = frozenset({"|u1", "|i1", "<u2", "<i2", "<u4", "<i4", "<f2", "<f4"})
#: "offset" (new in version 3): where in each cell its points lie, 1 channel of uint8.
#: "delta" (new in version 6): a delta frame's depth, offset and colour maps in one (`zdelta`).
RESIDUAL_CHANNELS: Final = frozenset({"depth", "color", "offset", "delta"})
CONTROL_COMMANDS: Final = frozenset({"set_residual_level", "set_live", "request_model", "request_keyframe"})

# Live capture messages (CaptureFrame, RigInfo; issue 5).
#: Largest image side of a captured depth/colour frame, in pixels.
MAX_IMAGE_DIM: Final = 4096
#: Largest number of camera clusters in a rig.
MAX_CLUSTERS: Final = 64
MAX_CLUSTER_NAME_LEN: Final = 64
#: | R R^T - I | tolerance (max abs entry) for a camera rotation.
ROTATION_TOL: Final = 1e-5
