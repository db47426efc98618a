"""Class and state colours for debug images (BGR, OpenCV order)."""

CLASS_BGR = {
    "car": (255, 160, 40), "truck": (40, 120, 255), "bus": (0, 200, 255), "motorcycle": (200, 60, 200),
    "bicycle": (120, 220, 60), "person": (60, 60, 255), "traffic_light": (0, 255, 255),
    "stop_sign": (0, 0, 220), "cone": (0, 140, 255), "other": (180, 180, 180), "unknown": (128, 128, 128),
}


def class_color(cls: str) -> tuple[int, int, int]:
    return CLASS_BGR.get(cls, CLASS_BGR["unknown"])
