"""Sensor widths (mm, along the image's long side) by camera make and model.

The database shipped in ``zedmap_gis/data/sensor_data.json`` (about 3,700 models,
keyed "Make Model" as EXIF writes them) is OpenSfM's, Simplified BSD licence
(``data/LICENSE.OpenSfM``, attribution in ``data/sensor_data.readme.txt``). EXIF spells
makes and models in many ways ("NIKON CORPORATION" / "COOLPIX S2800", "Canon" /
"Canon PowerShot ELPH 300 HS", NUL-padded "DJI" / "FC350"): :func:`sensor_key`
normalises them and :func:`lookup_sensor` tries the spellings in turn.
"""

from __future__ import annotations

import functools
import json
import re
from dataclasses import dataclass
from importlib import resources

#: Drone cameras the database lacks (sensor width in mm along the long side, by EXIF
#: model; every image these cameras write spans the full sensor width, 16:9 modes crop
#: the short side).
EXTRA_SENSOR_WIDTH_MM: dict[str, tuple[str, float]] = {
    "FC7203": ("DJI", 6.17),  # Mavic Mini
    "FC3170": ("DJI", 6.4),  # Mavic Air 2
    "FC3582": ("DJI", 9.7),  # Mini 3 Pro
    "FC8482": ("DJI", 9.7),  # Mini 4 Pro
    "FC6310S": ("DJI", 13.2),  # Phantom 4 Pro V2
    "FC6310R": ("DJI", 13.2),  # Phantom 4 RTK
    "FC6510": ("DJI", 13.2),  # Zenmuse X4S
    "FC6520": ("DJI", 17.3),  # Zenmuse X5S
    "FC3411": ("DJI", 13.2),  # Air 2S
    "L1D-20C": ("Hasselblad", 13.2),  # Mavic 2 Pro
    "M3E": ("DJI", 17.3),  # Mavic 3 Enterprise
    "ILCE-6000": ("Sony", 23.5),  # Sony a6000
    "DSC-RX100M3": ("Sony", 13.2),  # Sony RX100 III
    "SIMULATOR": ("ZEDMAP", 6.17),  # zedmap's flight simulator (also writes a camera file)
}

# Company names EXIF writes -> the brand the database uses (casefolded).
_MAKE_ALIASES = {
    "nikon corporation": "nikon",
    "nikon corp.": "nikon",
    "eastman kodak company": "kodak",
    "olympus imaging corp.": "olympus",
    "olympus_imaging_corp.": "olympus",
    "olympus corporation": "olympus",
    "olympus optical co.,ltd": "olympus",
    "om digital solutions": "olympus",
    "pentax corporation": "pentax",
    "asahi optical co.,ltd": "pentax",
    "ricoh imaging company, ltd.": "ricoh",
    "pentax ricoh imaging": "pentax",
    "samsung techwin": "samsung",
    "samsung techwin co., ltd.": "samsung",
    "samsung electronics": "samsung",
    "konica minolta camera, inc.": "konica-minolta",
    "konica minolta": "konica-minolta",
    "minolta co., ltd.": "minolta",
    "casio computer co.,ltd.": "casio",
    "casio computer co.,ltd": "casio",
    "leica camera ag": "leica",
    "sanyo electric co.,ltd.": "sanyo",
    "seiko epson corp.": "epson",
    "fujifilm corporation": "fujifilm",
    "fuji photo film co., ltd.": "fujifilm",
    "hewlett-packard": "hp",
    "sigma corporation": "sigma",
    "general imaging co.": "ge",
    "lg electronics": "lg",
}


def clean_text(value: object) -> str | None:
    """An EXIF string without NUL padding and with single spaces; ``None`` when empty."""
    if value is None:
        return None
    if isinstance(value, bytes):
        value = value.decode("latin-1", errors="replace")
    text = " ".join(str(value).replace("\x00", " ").split())
    return text or None


def _norm(text: str) -> str:
    return " ".join(text.replace("\x00", " ").split()).casefold()


def brand(make: str | None) -> str:
    """The brand of an EXIF make, casefolded ("NIKON CORPORATION" -> "nikon")."""
    if not make:
        return ""
    m = _norm(make)
    return _MAKE_ALIASES.get(m, m)


def sensor_key(make: str | None, model: str | None) -> str:
    """A camera's key, "Make Model" as the database spells it: NULs and repeated spaces
    dropped, the company name reduced to its brand and a model that repeats the make
    ("Canon" / "Canon PowerShot ...", "Canon Canon PowerShot ...") written once."""
    b = brand(make)
    mo = _norm(model or "")
    first = _norm(make or "").split(" ")[0] if make else ""
    for prefix in {b, _norm(make or ""), first} - {""}:
        while mo == prefix or mo.startswith(prefix + " "):
            mo = mo[len(prefix):].strip()
    return " ".join(x for x in (b, mo) if x)


@dataclass(frozen=True)
class SensorEntry:
    """A sensor width found for a camera: ``width_mm`` and where: ``key`` (the entry's
    name) in ``table`` (``"database"`` or ``"table"``, zedmap's own small list)."""

    width_mm: float
    key: str
    table: str


@functools.lru_cache(maxsize=1)
def _database() -> tuple[dict[str, tuple[str, float]], dict[str, list[tuple[str, str, float]]]]:
    """The database indexed by :func:`sensor_key`, and by brand: (model part, key, width)."""
    raw = json.loads(resources.files("zedmap_gis").joinpath("data/sensor_data.json").read_text(encoding="utf-8"))
    exact: dict[str, tuple[str, float]] = {}
    by_brand: dict[str, list[tuple[str, str, float]]] = {}
    for key, width in raw.items():
        try:
            w = float(width)
        except (TypeError, ValueError):
            continue
        if not w > 0:
            continue
        key = " ".join(key.split())
        exact.setdefault(_norm(key), (key, w))
        parts = key.split(None, 1)
        if len(parts) == 2:
            k = sensor_key(parts[0], parts[1])
            exact.setdefault(k, (key, w))
            by_brand.setdefault(brand(parts[0]), []).append((k.split(" ", 1)[1] if " " in k else "", key, w))
    return exact, by_brand


def database_size() -> int:
    """How many models the shipped database holds."""
    return len({k for k, _ in _database()[0].values()})


def _model_token(model: str) -> str:
    return re.sub(r"[\s_-]+", "", model.casefold())


def lookup_sensor(make: str | None, model: str | None) -> SensorEntry | None:
    """The sensor width of a camera by its EXIF make and model, or ``None`` when unknown.

    Tries, in order: "Make Model" as written, the normalised :func:`sensor_key`, the
    model alone (when it names the make), a database model of the same brand that ends
    with the EXIF model ("Panasonic" / "DMC-FZ200" is "Panasonic Lumix DMC-FZ200"; only
    when one model matches), then zedmap's table of drone cameras the database lacks."""
    if not model:
        return None
    exact, by_brand = _database()
    for cand in (f"{make or ''} {model}", sensor_key(make, model), model):
        hit = exact.get(_norm(cand))
        if hit is not None:
            return SensorEntry(hit[1], hit[0], "database")
    key = sensor_key(make, model)
    b, _, mo = key.partition(" ")
    if b and mo:
        tail = [(k, w) for part, k, w in by_brand.get(b, []) if part.endswith(" " + mo)]
        if len({w for _, w in tail}) == 1:
            return SensorEntry(tail[0][1], tail[0][0], "database")
    tok = _model_token(model)
    for name, (extra_make, width) in EXTRA_SENSOR_WIDTH_MM.items():
        if _model_token(name) == tok:
            return SensorEntry(width, f"{extra_make} {name}", "table")
    return None
