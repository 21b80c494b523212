"""The message types of the export and their definitions, as ``ros2 bag record`` stores them.

This module owns the names of the types the export writes (``tf2_msgs``,
``sensor_msgs``, ``visualization_msgs`` and ``foxglove_msgs``), their ``.msg``
texts, and :func:`message_definition`, the concatenated text of a schema record
(``ros2msg`` encoding). The records and their CDR are in
:mod:`mocaptools.export.messages`.
"""

from __future__ import annotations

from ..errors import MocapError
from ..rosmsg import HEADER_MSG, IMAGE_DEFINITION, IMAGE_SCHEMA, MSG_SEPARATOR, TIME_MSG

__all__ = ["TF_SCHEMA", "CAMERA_INFO_SCHEMA", "MARKER_ARRAY_SCHEMA", "IMAGE_ANNOTATIONS_SCHEMA", "IMAGE_SCHEMA",
           "message_definition"]

TF_SCHEMA = "tf2_msgs/msg/TFMessage"
CAMERA_INFO_SCHEMA = "sensor_msgs/msg/CameraInfo"
MARKER_ARRAY_SCHEMA = "visualization_msgs/msg/MarkerArray"
IMAGE_ANNOTATIONS_SCHEMA = "foxglove_msgs/msg/ImageAnnotations"

_XYZ = "float64 x\nfloat64 y\nfloat64 z\n"
_RGBA64 = "float64 r\nfloat64 g\nfloat64 b\nfloat64 a\n"

# The .msg texts of ROS 2 Humble / Jazzy (comments dropped; Header and Time as rosmsg.py
# stores them) and of foxglove_msgs 3.2.5 and later (foxglove-sdk's ros/src/foxglove_msgs/ros2,
# where ImageAnnotations starts with a timestamp and it and every annotation end with a
# KeyValuePair[] metadata). Type names are fully qualified.
_MSG = {
    "builtin_interfaces/Time": TIME_MSG,
    "builtin_interfaces/Duration": "int32 sec\nuint32 nanosec\n",
    "std_msgs/Header": HEADER_MSG,
    "std_msgs/ColorRGBA": "float32 r\nfloat32 g\nfloat32 b\nfloat32 a\n",
    "geometry_msgs/Vector3": _XYZ,
    "geometry_msgs/Point": _XYZ,
    "geometry_msgs/Quaternion": "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
    "geometry_msgs/Pose": "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n",
    "geometry_msgs/Transform": "geometry_msgs/Vector3 translation\ngeometry_msgs/Quaternion rotation\n",
    "geometry_msgs/TransformStamped": (
        "std_msgs/Header header\nstring child_frame_id # the frame id of the child frame\n"
        "geometry_msgs/Transform transform\n"
    ),
    "tf2_msgs/TFMessage": "geometry_msgs/TransformStamped[] transforms\n",
    "sensor_msgs/RegionOfInterest": (
        "uint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify\n"
    ),
    "sensor_msgs/CameraInfo": (
        "std_msgs/Header header\n"
        "uint32 height\nuint32 width\n"
        "string distortion_model\n"
        "float64[] d\n"
        "float64[9]  k # 3x3 row-major matrix\n"
        "float64[9]  r # 3x3 row-major matrix\n"
        "float64[12] p # 3x4 row-major matrix\n"
        "uint32 binning_x\nuint32 binning_y\n"
        "sensor_msgs/RegionOfInterest roi\n"
    ),
    "sensor_msgs/CompressedImage": "std_msgs/Header header\nstring format\nuint8[] data\n",
    "visualization_msgs/UVCoordinate": "float32 u\nfloat32 v\n",
    "visualization_msgs/MeshFile": "string filename\nuint8[] data\n",
    "visualization_msgs/Marker": (
        "int32 ARROW=0\nint32 CUBE=1\nint32 SPHERE=2\nint32 CYLINDER=3\nint32 LINE_STRIP=4\n"
        "int32 LINE_LIST=5\nint32 CUBE_LIST=6\nint32 SPHERE_LIST=7\nint32 POINTS=8\n"
        "int32 TEXT_VIEW_FACING=9\nint32 MESH_RESOURCE=10\nint32 TRIANGLE_LIST=11\n"
        "int32 ADD=0\nint32 MODIFY=0\nint32 DELETE=2\nint32 DELETEALL=3\n"
        "std_msgs/Header header\n"
        "string ns\n"
        "int32 id\n"
        "int32 type\n"
        "int32 action\n"
        "geometry_msgs/Pose pose\n"
        "geometry_msgs/Vector3 scale\n"
        "std_msgs/ColorRGBA color\n"
        "builtin_interfaces/Duration lifetime\n"
        "bool frame_locked\n"
        "geometry_msgs/Point[] points\n"
        "std_msgs/ColorRGBA[] colors\n"
        "string texture_resource\n"
        "sensor_msgs/CompressedImage texture\n"
        "visualization_msgs/UVCoordinate[] uv_coordinates\n"
        "string text\n"
        "string mesh_resource\n"
        "visualization_msgs/MeshFile mesh_file\n"
        "bool mesh_use_embedded_materials\n"
    ),
    "visualization_msgs/MarkerArray": "visualization_msgs/Marker[] markers\n",
    "foxglove_msgs/Color": _RGBA64,
    "foxglove_msgs/Point2": "float64 x\nfloat64 y\n",
    "foxglove_msgs/KeyValuePair": "string key\nstring value\n",
    "foxglove_msgs/CircleAnnotation": (
        "builtin_interfaces/Time timestamp\n"
        "foxglove_msgs/Point2 position\n"
        "float64 diameter\n"
        "float64 thickness\n"
        "foxglove_msgs/Color fill_color\n"
        "foxglove_msgs/Color outline_color\n"
        "foxglove_msgs/KeyValuePair[] metadata\n"
    ),
    "foxglove_msgs/PointsAnnotation": (
        "builtin_interfaces/Time timestamp\n"
        "uint8 UNKNOWN=0\nuint8 POINTS=1\nuint8 LINE_LOOP=2\nuint8 LINE_STRIP=3\nuint8 LINE_LIST=4\n"
        "uint8 type\n"
        "foxglove_msgs/Point2[] points\n"
        "foxglove_msgs/Color outline_color\n"
        "foxglove_msgs/Color[] outline_colors\n"
        "foxglove_msgs/Color fill_color\n"
        "float64 thickness\n"
        "foxglove_msgs/KeyValuePair[] metadata\n"
    ),
    "foxglove_msgs/TextAnnotation": (
        "builtin_interfaces/Time timestamp\n"
        "foxglove_msgs/Point2 position\n"
        "string text\n"
        "float64 font_size\n"
        "foxglove_msgs/Color text_color\n"
        "foxglove_msgs/Color background_color\n"
        "foxglove_msgs/KeyValuePair[] metadata\n"
    ),
    "foxglove_msgs/ImageAnnotations": (
        "builtin_interfaces/Time timestamp\n"
        "foxglove_msgs/CircleAnnotation[] circles\n"
        "foxglove_msgs/PointsAnnotation[] points\n"
        "foxglove_msgs/TextAnnotation[] texts\n"
        "foxglove_msgs/KeyValuePair[] metadata\n"
    ),
}


def _dependencies(name: str) -> list[str]:
    """The complex field types of a message, in order of first use."""
    out = []
    for line in _MSG[name].splitlines():
        words = line.split("#", 1)[0].split()
        if len(words) < 2 or "=" in line.split("#", 1)[0]:
            continue
        kind = words[0].split("[", 1)[0]
        if "/" in kind and kind not in out:
            out.append(kind)
    return out


def message_definition(schema_name: str) -> str:
    """The concatenated message definition of a schema, as ``ros2 bag record`` stores it.

    The message's own text, then every type it depends on (depth first, each once)
    after a line of 80 ``=`` and ``MSG: package/Type``.

    Parameters
    ----------
    schema_name : str
        For example ``tf2_msgs/msg/TFMessage``; ``sensor_msgs/msg/Image`` too.

    Returns
    -------
    str
        The text of the schema record's ``data``.

    Raises
    ------
    MocapError
        For a type this module does not write.
    """
    if schema_name == IMAGE_SCHEMA:
        return IMAGE_DEFINITION
    short = schema_name.replace("/msg/", "/")
    if short not in _MSG:
        known = ", ".join(sorted(n.replace("/", "/msg/", 1) for n in _MSG))
        raise MocapError(f"Expected one of the message types {known}, got {schema_name!r}.")
    order: list[str] = []

    def visit(name: str) -> None:
        for dep in _dependencies(name):
            if dep not in order and dep != short:
                order.append(dep)
                visit(dep)

    visit(short)
    return _MSG[short] + "".join(MSG_SEPARATOR + f"MSG: {dep}\n" + _MSG[dep] for dep in order)
