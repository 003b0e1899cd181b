"""GNSS and INS input: a streaming parser for NMEA 0183 and VectorNav ASCII, and a UTM projector.

`GnssParser` takes the serial stream in arbitrary byte chunks (it splits on line ends and keeps partial lines), checks
every sentence's checksum and turns the sentences it understands into `GnssFix` and `Heading` records. It never
raises on input bytes: whatever it cannot use is counted in `stats` and skipped.

NMEA 0183 (``format="nmea"``, any talker: GP, GN, GL, GA, GB, BD, ...), parsed with pynmeagps:

- ``GGA`` position, altitude, fix quality, satellites, HDOP: one `GnssFix` per GGA. Speed and course are attached
  when an RMC or VTG arrived since the previous GGA (receivers send RMC/VTG before GGA in the same epoch; when they
  send them after, the values are one epoch old).
- ``RMC`` date (and time, speed, course). It also yields a `GnssFix` (no altitude, satellites or HDOP) as long as the
  stream has carried no GGA, so RMC-only receivers work; once a GGA was seen RMC only supplies date, speed and course.
  Its mode indicator becomes the GGA-style quality (A 1, D 2, P 3, R 4, F 5, E 6, M 7, S 8, N 0).
- ``ZDA`` date and time (no record).
- ``VTG`` speed and course over ground; ``HDT`` and ``THS`` true heading -> `Heading`.

Which fixes are measurements: `GnssFix.usable`. GGA quality 0 (no fix), 6 (estimated: the receiver's own dead
reckoning, e.g. in a tunnel), 7 (manual input) and 8 (simulator), and RMC mode N/E/M/S, carry a position that is not a
GNSS measurement of where the antenna is: the fusion must not take them (the daemon's core and the interchange reader
skip fixes that are not ``usable``); `decode` shows them, with ``"usable": false``. `GnssFix.valid` only says that
a position is there.

VectorNav ASCII (``format="vectornav"``): ``$VNYMR`` / ``$VNYPR`` (yaw, pitch, roll, ...) -> `Heading`; ``$VNINS``
(GPS time of week, week, INS status, yaw, pitch, roll, lat, lon, alt, velocity NED, uncertainties) -> `GnssFix` and
`Heading`; ``$VNGPS`` (time, week, fix type, satellites, lat, lon, alt, velocity, accuracies) -> `GnssFix`. Both the
8-bit XOR checksum ``*XX`` and the 16-bit CRC ``*XXXX`` (CRC-16/CCITT as VectorNav computes it: poly 0x1021,
initial value 0, no reflection, over the bytes between ``$`` and ``*``) are verified.

Time: ``t_utc_s`` is POSIX seconds (UTC). GGA carries only the time of day; the date comes from the latest dated
sentence (RMC with a date, or ZDA), or from ``date=`` given to the parser. A GGA (or an RMC without a date) before
any date is known has ``t_utc_s = None``: the parser never guesses the date from the host clock (a host without RTC
or network is days off, and a wrong date would be mapped to a wrong time). Consumers time such a fix by its arrival
(the daemon's core) or skip it; they never map it through a UTC clock. Once dated, later times of day follow on
from the previous one, choosing among the day before, the same day and the day after the one nearest to it (a time
of day that goes back by more than 12 h is the next day), so a drive across midnight stays continuous. VectorNav
GPS time is converted to UTC with the leap-second table below.

Headings: compass and INS yaw is clockwise from north (degrees); the ENU yaw (REP-103: 0 = east, counter-clockwise
positive) is ``yaw_enu = wrap(pi/2 - radians(heading))`` into [-pi, pi).

`UtmProjector` (pyproj) picks the UTM zone at the first fix (with the Norway and Svalbard exceptions) and keeps it
for the session, so a drive across a zone border stays in one metric frame.
"""

from __future__ import annotations

import datetime as _dt
import math
import re
from dataclasses import asdict, dataclass
from typing import Any, overload

import numpy as np
import numpy.typing as npt
from pynmeagps import VALCKSUM, NMEAMessage, NMEAReader
from pynmeagps.exceptions import NMEAMessageError, NMEAParseError, NMEATypeError
from pynmeagps.nmeatypes_get import NMEA_PAYLOADS_GET

KNOT_M_S = 1852.0 / 3600.0
MAX_LINE = 512  # bytes; NMEA allows 82, VectorNav sentences stay under 250: longer runs are garbage
GPS_EPOCH_POSIX = 315964800  # 1980-01-06T00:00:00Z
# GPS - UTC in seconds from the UTC date it took effect (IERS Bulletin C); no leap second since 2017-01-01.
_GPS_UTC_LEAPS = tuple(
    (_dt.datetime(y, m, 1, tzinfo=_dt.UTC).timestamp(), n)
    for (y, m), n in zip(
        [
            (1981, 7),
            (1982, 7),
            (1983, 7),
            (1985, 7),
            (1988, 1),
            (1990, 1),
            (1991, 1),
            (1992, 7),
            (1993, 7),
            (1994, 7),
            (1996, 1),
            (1997, 7),
            (1999, 1),
            (2006, 1),
            (2009, 1),
            (2012, 7),
            (2015, 7),
            (2017, 1),
        ],
        range(1, 19),
        strict=True,
    )
)
_DAY_S = 86400.0
_HEX = frozenset(b"0123456789abcdefABCDEF")
_LINE_END = re.compile(rb"[\r\n]")
_TIME_PREFIX = re.compile(rb"^\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*,\s*$")
# RMC/GNS position mode indicator -> GGA-style fix quality
_MODE_QUALITY = {"A": 1, "D": 2, "P": 3, "R": 4, "F": 5, "E": 6, "M": 7, "S": 8, "N": 0}
# GGA fix qualities whose position is not a GNSS measurement: no fix, estimated (dead reckoning), manual, simulator
NOT_MEASURED_QUALITIES = frozenset({0, 6, 7, 8})

FORMATS = ("nmea", "vectornav")


@dataclass(frozen=True)
class GnssFix:
    """One position fix. ``None`` where the sentence does not give the value.

    ``fix_quality`` follows GGA: 0 no fix (ignore the fix), 1 GPS, 2 DGPS, 3 PPS, 4 RTK fixed, 5 RTK float,
    6 estimated (dead reckoning), 7 manual, 8 simulation; only `usable` fixes are measurements. ``t_utc_s`` is None
    when the sentence has no time or no date is known yet. ``course_deg`` is clockwise from true north.
    """

    t_utc_s: float | None
    lat_deg: float | None
    lon_deg: float | None
    alt_m: float | None = None
    fix_quality: int = 0
    num_sv: int | None = None
    hdop: float | None = None
    speed_m_s: float | None = None
    course_deg: float | None = None
    source: str = "GGA"  # sentence it came from: GGA, RMC, VNINS, VNGPS

    @property
    def valid(self) -> bool:
        """A position is there: fix quality above 0 and a latitude and longitude (see `usable`)."""
        return self.fix_quality > 0 and self.lat_deg is not None and self.lon_deg is not None

    @property
    def usable(self) -> bool:
        """A GNSS measurement the fusion may use: `valid`, and the quality is not 6 (estimated, dead reckoning),
        7 (manual) or 8 (simulator) (`NOT_MEASURED_QUALITIES`; RMC modes E, M, S likewise)."""
        return self.valid and self.fix_quality not in NOT_MEASURED_QUALITIES

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: ``kind="fix"`` plus every field and ``usable``."""
        return {"kind": "fix", **asdict(self), "usable": self.usable}


@dataclass(frozen=True)
class Heading:
    """A true heading converted to ENU yaw (rad, 0 = east, counter-clockwise positive, in [-pi, pi))."""

    yaw_enu: float
    source: str  # HDT, THS, VNYMR, VNYPR, VNINS
    t_utc_s: float | None = None  # only where the sentence carries time (VNINS)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: ``kind="heading"`` plus every field."""
        return {"kind": "heading", **asdict(self)}


@overload
def wrap_angle(a: float) -> float: ...
@overload
def wrap_angle(a: npt.ArrayLike) -> npt.NDArray[np.float64]: ...
def wrap_angle(a: Any) -> Any:
    """Wrap angles in radians (a float, or element-wise an array) into [-pi, pi)."""
    if isinstance(a, float):
        return (a + math.pi) % (2.0 * math.pi) - math.pi
    return (np.asarray(a) + math.pi) % (2.0 * math.pi) - math.pi


def compass_to_enu(heading_deg: float) -> float:
    """Compass heading (degrees clockwise from north) -> ENU yaw (radians counter-clockwise from east)."""
    return wrap_angle(math.pi / 2.0 - math.radians(heading_deg))


def enu_to_compass(yaw_enu: float) -> float:
    """ENU yaw (rad) -> compass heading in degrees clockwise from north, in [0, 360)."""
    return math.degrees(math.pi / 2.0 - yaw_enu) % 360.0


def nmea_checksum(content: bytes) -> int:
    """NMEA 0183 / VectorNav 8-bit checksum: XOR of the bytes between ``$`` and ``*``."""
    c = 0
    for b in content:
        c ^= b
    return c


def vectornav_crc16(content: bytes) -> int:
    """VectorNav 16-bit CRC (CRC-16/CCITT, poly 0x1021, initial value 0, no reflection or final xor)."""
    crc = 0
    for b in content:
        crc ^= b << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
            crc &= 0xFFFF
    return crc


def gps_to_utc(week: int, tow_s: float) -> float:
    """GPS week and time of week -> POSIX UTC seconds (leap seconds from the built-in table)."""
    t_gps = GPS_EPOCH_POSIX + week * 604800.0 + tow_s
    leap = 0
    for start, n in _GPS_UTC_LEAPS:
        if t_gps - n >= start:
            leap = n
    return t_gps - leap


def utc_to_gps(t_utc_s: float) -> tuple[int, float]:
    """POSIX UTC seconds -> GPS week and time of week in seconds (inverse of `gps_to_utc`)."""
    leap = 0
    for start, n in _GPS_UTC_LEAPS:
        if t_utc_s >= start:
            leap = n
    t_gps = t_utc_s + leap - GPS_EPOCH_POSIX
    week = int(t_gps // 604800)
    return week, t_gps - week * 604800.0


def _tod_seconds(t: _dt.time) -> float:
    return t.hour * 3600.0 + t.minute * 60.0 + t.second + t.microsecond * 1e-6


def _day_start(t_utc_s: float) -> float:
    return math.floor(t_utc_s / _DAY_S) * _DAY_S


class GnssParser:
    """Streaming parser of a GNSS receiver's or an INS's serial output (see the module docstring).

    ``feed`` never raises on input. ``stats`` counts: ``lines`` (complete lines seen), ``sentences_ok`` (checksum
    good and used), ``checksum_errors``, ``no_checksum`` (sentence without ``*hh``: skipped), ``malformed`` (good
    checksum but bad or missing fields), ``unsupported`` (good checksum, a sentence type this parser does not use,
    such as GSV or GSA), ``too_long`` (runs longer than `MAX_LINE` without a line end), ``garbage`` (lines with no
    ``$`` sentence), ``comments`` (lines starting with ``#``, as in gpsd logs), ``bytes_skipped`` (garbage bytes,
    incl. anything before a sentence's ``$``), ``fixes`` and ``headings`` (records produced), ``duplicate_epochs``
    (a GGA for an epoch already reported by an RMC at the start of a stream).
    """

    _STAT_KEYS = (
        "lines",
        "sentences_ok",
        "checksum_errors",
        "no_checksum",
        "malformed",
        "unsupported",
        "too_long",
        "garbage",
        "comments",
        "bytes_skipped",
        "fixes",
        "headings",
        "duplicate_epochs",
    )
    # the counters of what was read and used; every other counter counts something skipped (and why)
    _USED_KEYS = ("lines", "sentences_ok", "fixes", "headings")
    SKIP_KEYS = tuple(sorted(set(_STAT_KEYS) - set(_USED_KEYS), key=_STAT_KEYS.index))

    def __init__(self, format: str = "nmea", date: _dt.date | None = None, require_checksum: bool = True) -> None:
        """``date`` (UTC) dates the fixes before the stream's first dated sentence (RMC, ZDA); without it they have
        no time."""
        if format not in FORMATS:
            raise ValueError(f"GnssParser format must be one of {FORMATS}, got {format!r}")
        self.format = format
        self.require_checksum = require_checksum
        self._buf = bytearray()
        self._stats = dict.fromkeys(self._STAT_KEYS, 0)
        self._ref_utc: float | None = None  # last absolute UTC time of a dated sentence
        if date is not None:
            self._ref_utc = _dt.datetime(date.year, date.month, date.day, 12, tzinfo=_dt.UTC).timestamp()
        self._gga_seen = False
        self._last_rmc_fix_tod: float | None = None
        self._motion: tuple[float | None, float | None] | None = None  # (speed_m_s, course_deg) since last GGA

    # ------------------------------------------------------------------------------------------------ public

    @property
    def stats(self) -> dict[str, int]:
        """A copy of the counters (see the class docstring)."""
        return dict(self._stats)

    def feed(self, data: bytes | bytearray | memoryview, t_host: float | None = None) -> list[GnssFix | Heading]:
        """Parse a chunk; returns the records completed by it, in stream order. Never raises on input bytes.

        ``t_host`` (the host clock when the chunk arrived) is accepted for the callers' convenience and not used: the
        records depend on the bytes alone (the host clock never dates a fix; see the module docstring).
        """
        del t_host
        out: list[GnssFix | Heading] = []
        self._buf += data
        start = 0
        buf = self._buf
        while True:
            m = _LINE_END.search(buf, start)
            if m is None:
                break
            end = m.start()
            if end > start:
                self._stats["lines"] += 1
                out.extend(self._line(bytes(buf[start:end]))[1])
            start = end + 1
        del buf[:start]
        if len(buf) > MAX_LINE:
            # A run without a line end: keep only a sentence that may still complete, drop the rest.
            keep_from = buf.rfind(b"$")
            if keep_from < 0 or len(buf) - keep_from > MAX_LINE:
                keep_from = len(buf)
            self._stats["too_long"] += 1
            self._stats["bytes_skipped"] += keep_from
            del buf[:keep_from]
        return out

    def flush(self) -> list[GnssFix | Heading]:
        """Parse a final line that had no line end (end of a file)."""
        rest = bytes(self._buf)
        self._buf.clear()
        if not rest.strip():
            return []
        self._stats["lines"] += 1
        return self._line(rest)[1]

    def parse_line(self, line: bytes) -> tuple[float | None, list[GnssFix | Heading]]:
        """Parse one complete line of a log; returns its ``t,`` prefix (a host time, as in the interchange
        ``gps.nmea``) or None, and the records. Comments (``#``) and blank lines give nothing."""
        self._stats["lines"] += 1
        return self._line(line)

    # ------------------------------------------------------------------------------------------------ lines

    def _line(self, line: bytes) -> tuple[float | None, list[GnssFix | Heading]]:
        stripped = line.strip()
        if not stripped:
            return None, []
        if stripped[:1] == b"#":
            self._stats["comments"] += 1
            return None, []
        dollar = stripped.rfind(b"$")
        if dollar < 0:
            self._stats["garbage"] += 1
            self._stats["bytes_skipped"] += len(stripped)
            return None, []
        prefix_t: float | None = None
        if dollar:
            first = stripped.find(b"$")
            m = _TIME_PREFIX.match(stripped[:first]) if first == dollar else None
            if m is not None:
                prefix_t = float(m.group(1))
            else:
                self._stats["bytes_skipped"] += dollar
        sentence = stripped[dollar:]
        if len(sentence) > MAX_LINE:
            self._stats["too_long"] += 1
            self._stats["bytes_skipped"] += len(sentence)
            return prefix_t, []
        return prefix_t, self._sentence(sentence)

    def _sentence(self, s: bytes) -> list[GnssFix | Heading]:
        star = s.rfind(b"*")
        if star < 0:
            self._stats["no_checksum"] += 1
            return []
        content, cks = s[1:star], s[star + 1 :].strip()
        vn = content[:2] == b"VN"
        if vn != (self.format == "vectornav"):
            # A checksum-valid sentence of the other family is merely not ours.
            ok = set(cks) <= _HEX and (
                (len(cks) == 2 and int(cks, 16) == nmea_checksum(content))
                or (len(cks) == 4 and int(cks, 16) == vectornav_crc16(content))
            )
            self._stats["unsupported" if ok else "checksum_errors"] += 1
            return []
        if not cks or cks in (b"XX", b"XXXX"):  # VectorNav with checksums switched off
            if self.require_checksum or not vn:
                self._stats["no_checksum"] += 1
                return []
        elif not set(cks) <= _HEX or len(cks) not in ((2, 4) if vn else (2,)):
            self._stats["malformed"] += 1
            return []
        elif int(cks, 16) != (nmea_checksum(content) if len(cks) == 2 else vectornav_crc16(content)):
            self._stats["checksum_errors"] += 1
            return []
        try:
            text = content.decode("ascii")
        except UnicodeDecodeError:
            self._stats["malformed"] += 1
            return []
        try:
            return self._vectornav(text) if vn else self._nmea(s, text)
        except (ValueError, IndexError, TypeError, ArithmeticError, NMEAMessageError, NMEAParseError, NMEATypeError):
            self._stats["malformed"] += 1
            return []

    # ------------------------------------------------------------------------------------------------ NMEA

    def _nmea(self, sentence: bytes, content: str) -> list[GnssFix | Heading]:
        hdr = content.split(",", 1)[0]
        if hdr[:1] == "P" or len(hdr) != 5:  # proprietary ($PUBX, $PGRM...) or not talker + 3-letter type
            self._stats["unsupported"] += 1
            return []
        msgid = hdr[2:]
        handler = {
            "GGA": self._gga,
            "RMC": self._rmc,
            "ZDA": self._zda,
            "VTG": self._vtg,
            "HDT": self._hdt,
            "THS": self._ths,
        }.get(msgid)
        if handler is None:
            self._stats["unsupported"] += 1
            return []
        # The checksum is already verified; pynmeagps verifies it again (VALCKSUM) and parses the fields.
        msg = NMEAReader.parse(sentence, validate=VALCKSUM)
        if msg is None:
            self._stats["malformed"] += 1
            return []
        _check_fields(msg, msgid)
        out = handler(msg)
        self._stats["sentences_ok"] += 1
        return out

    def _utc_from_tod(self, tod: float) -> float | None:
        """UTC of a time of day: on the day that puts it nearest the last dated time; None before any date."""
        ref = self._ref_utc
        if ref is None:
            return None
        base = _day_start(ref) + tod
        t = min((base - _DAY_S, base, base + _DAY_S), key=lambda c: abs(c - ref))
        self._ref_utc = t
        return t

    def _gga(self, msg: NMEAMessage) -> list[GnssFix | Heading]:
        self._gga_seen = True
        tod = _tod_seconds(msg.time) if msg.time != "" else None
        if tod is not None and tod == self._last_rmc_fix_tod:
            self._last_rmc_fix_tod = None
            self._stats["duplicate_epochs"] += 1
            self._motion = None
            return []
        quality = _opt_int(msg.quality) or 0
        lat, lon = _lat_lon(msg)
        if lat is None or lon is None:
            quality = 0
        speed, course = self._motion if self._motion is not None else (None, None)
        self._motion = None
        fix = GnssFix(
            t_utc_s=self._utc_from_tod(tod) if tod is not None else None,
            lat_deg=lat,
            lon_deg=lon,
            alt_m=_opt_float(msg.alt),
            fix_quality=quality,
            num_sv=_opt_int(msg.numSV),
            hdop=_opt_float(msg.HDOP),
            speed_m_s=speed,
            course_deg=course,
            source="GGA",
        )
        self._stats["fixes"] += 1
        return [fix]

    def _rmc(self, msg: NMEAMessage) -> list[GnssFix | Heading]:
        tod = _tod_seconds(msg.time) if msg.time != "" else None
        t_utc: float | None = None
        if tod is not None:
            if isinstance(msg.date, _dt.date):
                t_utc = _dt.datetime(msg.date.year, msg.date.month, msg.date.day, tzinfo=_dt.UTC).timestamp() + tod
                self._ref_utc = t_utc
            else:
                t_utc = self._utc_from_tod(tod)
        spd = _opt_float(msg.spd)
        speed = spd * KNOT_M_S if spd is not None else None
        course = _opt_float(msg.cog)
        self._motion = (speed, course)
        if self._gga_seen:
            return []
        active = msg.status == "A"
        quality = _MODE_QUALITY.get(str(msg.posMode), 1) if active and getattr(msg, "posMode", "") else int(active)
        lat, lon = _lat_lon(msg)
        if lat is None or lon is None:
            quality = 0
        self._last_rmc_fix_tod = tod
        self._stats["fixes"] += 1
        return [
            GnssFix(
                t_utc_s=t_utc,
                lat_deg=lat,
                lon_deg=lon,
                fix_quality=quality,
                speed_m_s=speed,
                course_deg=course,
                source="RMC",
            )
        ]

    def _zda(self, msg: NMEAMessage) -> list[GnssFix | Heading]:
        if msg.time == "" or "" in (msg.day, msg.month, msg.year):
            raise ValueError("ZDA without time or date")
        day = _dt.datetime(int(msg.year), int(msg.month), int(msg.day), tzinfo=_dt.UTC).timestamp()
        self._ref_utc = day + _tod_seconds(msg.time)
        return []

    def _vtg(self, msg: NMEAMessage) -> list[GnssFix | Heading]:
        kmh = _opt_float(msg.sogk)
        knots = _opt_float(msg.sogn)
        speed = kmh / 3.6 if kmh is not None else (knots * KNOT_M_S if knots is not None else None)
        self._motion = (speed, _opt_float(msg.cogt))
        return []

    def _hdt(self, msg: NMEAMessage) -> list[GnssFix | Heading]:
        hdg = _opt_float(msg.headingT)
        if hdg is None:
            raise ValueError("HDT without heading")
        self._stats["headings"] += 1
        return [Heading(compass_to_enu(hdg), "HDT")]

    def _ths(self, msg: NMEAMessage) -> list[GnssFix | Heading]:
        hdg = _opt_float(msg.headt)
        if hdg is None or msg.mi == "V":  # V: data not valid
            return []
        self._stats["headings"] += 1
        return [Heading(compass_to_enu(hdg), "THS")]

    # ------------------------------------------------------------------------------------------------ VectorNav

    def _vectornav(self, content: str) -> list[GnssFix | Heading]:
        fields = content.split(",")
        kind = fields[0]
        if kind in ("VNYMR", "VNYPR"):
            if len(fields) != (13 if kind == "VNYMR" else 4):
                raise ValueError(f"{kind}: {len(fields) - 1} fields")
            yaw = _finite(fields[1])
            self._stats["sentences_ok"] += 1
            self._stats["headings"] += 1
            return [Heading(compass_to_enu(yaw), kind)]
        if kind == "VNINS":
            if len(fields) != 16:
                raise ValueError(f"VNINS: {len(fields) - 1} fields")
            tow, week, status = _finite(fields[1]), int(fields[2]), int(fields[3], 16)
            yaw = _finite(fields[4])
            lat, lon, alt = _finite(fields[7]), _finite(fields[8]), _finite(fields[9])
            vel_n, vel_e = _finite(fields[10]), _finite(fields[11])
            _lat_lon_check(lat, lon)
            mode, gnss_fix = status & 0x3, bool(status & 0x4)
            t_utc = gps_to_utc(week, tow) if week > 0 else None
            out: list[GnssFix | Heading] = [
                GnssFix(
                    t_utc_s=t_utc,
                    lat_deg=lat,
                    lon_deg=lon,
                    alt_m=alt,
                    fix_quality=1 if gnss_fix else 0,
                    speed_m_s=math.hypot(vel_n, vel_e),
                    course_deg=math.degrees(math.atan2(vel_e, vel_n)) % 360.0,
                    source="VNINS",
                )
            ]
            self._stats["fixes"] += 1
            if mode == 2:  # INS tracking within specification: the attitude (yaw) is usable
                out.append(Heading(compass_to_enu(yaw), "VNINS", t_utc))
                self._stats["headings"] += 1
            self._stats["sentences_ok"] += 1
            return out
        if kind == "VNGPS":
            if len(fields) != 16:
                raise ValueError(f"VNGPS: {len(fields) - 1} fields")
            tow, week, fix_type, num_sv = _finite(fields[1]), int(fields[2]), int(fields[3]), int(fields[4])
            lat, lon, alt = _finite(fields[5]), _finite(fields[6]), _finite(fields[7])
            vel_n, vel_e = _finite(fields[8]), _finite(fields[9])
            _lat_lon_check(lat, lon)
            self._stats["sentences_ok"] += 1
            self._stats["fixes"] += 1
            return [
                GnssFix(
                    t_utc_s=gps_to_utc(week, tow) if week > 0 else None,
                    lat_deg=lat,
                    lon_deg=lon,
                    alt_m=alt,
                    fix_quality=1 if fix_type >= 2 else 0,  # 0 none, 1 time only, 2 2D, 3 3D
                    num_sv=num_sv,
                    speed_m_s=math.hypot(vel_n, vel_e),
                    course_deg=math.degrees(math.atan2(vel_e, vel_n)) % 360.0,
                    source="VNGPS",
                )
            ]
        self._stats["unsupported"] += 1
        return []


def parse_log(
    data: bytes, format: str = "nmea", date: _dt.date | None = None
) -> list[tuple[float | None, GnssFix | Heading]]:
    """Parse a whole log (gpsd-style with ``#`` comments, or the interchange ``gps.nmea`` with optional ``t,``
    prefixes). Returns (prefix time or None, record) pairs in file order."""
    parser = GnssParser(format, date=date)
    out: list[tuple[float | None, GnssFix | Heading]] = []
    for line in _LINE_END.split(data):
        if line.strip():
            t, items = parser.parse_line(line)
            out.extend((t, item) for item in items)
    return out


# ---------------------------------------------------------------------------------------------------- helpers


def _check_fields(msg: NMEAMessage, msgid: str) -> None:
    """pynmeagps turns unparseable fields into ''; treat a non-empty raw field that parsed to '' as malformed."""
    names = list(NMEA_PAYLOADS_GET[msgid])
    for name, raw in zip(names, msg.payload, strict=False):
        if raw.strip() and getattr(msg, name, "") == "":
            raise ValueError(f"{msgid}: bad field {name}={raw!r}")


def _opt_float(v: Any) -> float | None:
    if v == "" or v is None:
        return None
    f = float(v)
    return f if math.isfinite(f) else None


def _opt_int(v: Any) -> int | None:
    return None if v == "" or v is None else int(v)


def _finite(s: str) -> float:
    f = float(s)
    if not math.isfinite(f):
        raise ValueError(f"not finite: {s!r}")
    return f


def _lat_lon_check(lat: float, lon: float) -> None:
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
        raise ValueError(f"position out of range: {lat}, {lon}")


def _lat_lon(msg: NMEAMessage) -> tuple[float | None, float | None]:
    lat, lon = _opt_float(msg.lat), _opt_float(msg.lon)
    if lat is None or lon is None:
        return None, None
    _lat_lon_check(lat, lon)
    return lat, lon


# ---------------------------------------------------------------------------------------------------- UTM


def utm_zone(lat_deg: float, lon_deg: float) -> tuple[int, bool]:
    """UTM zone number and hemisphere (north=True) of a position, with the Norway (32V) and Svalbard (31X-37X)
    exceptions."""
    lon = ((lon_deg + 180.0) % 360.0) - 180.0
    zone = int((lon + 180.0) // 6.0) + 1
    zone = min(max(zone, 1), 60)
    if 56.0 <= lat_deg < 64.0 and 3.0 <= lon < 12.0:
        zone = 32
    elif 72.0 <= lat_deg <= 84.0 and 0.0 <= lon < 42.0:
        zone = 31 if lon < 9.0 else 33 if lon < 21.0 else 35 if lon < 33.0 else 37
    return zone, lat_deg >= 0.0


class UtmProjector:
    """WGS84 degrees -> UTM metres (easting, northing) in one zone for the whole session.

    The zone is chosen at the first call of `to_utm` (the first fix) unless given, and kept afterwards, also when the
    vehicle crosses into the next zone (positions stay continuous; UTM distortion grows slowly outside the zone).
    """

    def __init__(self, zone: int | None = None, north: bool | None = None) -> None:
        self._zone: int | None = None
        self._north: bool = True
        self._fwd: Any = None
        self._inv: Any = None
        if zone is not None:
            self._set(zone, True if north is None else north)

    def _set(self, zone: int, north: bool) -> None:
        from pyproj import Transformer

        if not 1 <= zone <= 60:
            raise ValueError(f"UTM zone must be 1..60, got {zone}")
        self._zone, self._north = zone, north
        self._fwd = Transformer.from_crs("EPSG:4326", f"EPSG:{self.epsg}", always_xy=True)
        self._inv = Transformer.from_crs(f"EPSG:{self.epsg}", "EPSG:4326", always_xy=True)

    @property
    def zone(self) -> int | None:
        """The UTM zone number (1..60), None before the first fix."""
        return self._zone

    @property
    def north(self) -> bool:
        """True for the northern hemisphere (EPSG 326xx), False for the southern (327xx)."""
        return self._north

    @property
    def epsg(self) -> int:
        """EPSG code of the zone's CRS (WGS 84 / UTM zone ...)."""
        if self._zone is None:
            raise ValueError("UTM zone not chosen yet (no fix projected)")
        return (32600 if self._north else 32700) + self._zone

    @property
    def is_set(self) -> bool:
        """True once the zone is chosen (given to the constructor, or at the first `to_utm`)."""
        return self._zone is not None

    def describe(self) -> str:
        """E.g. ``"33N"``; ``"unset"`` before the first fix."""
        return "unset" if self._zone is None else f"{self._zone}{'N' if self._north else 'S'}"

    @overload
    def to_utm(self, lat_deg: float, lon_deg: float) -> tuple[float, float]: ...
    @overload
    def to_utm(
        self, lat_deg: npt.ArrayLike, lon_deg: npt.ArrayLike
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]: ...
    def to_utm(self, lat_deg: Any, lon_deg: Any) -> Any:
        """Project (scalars or arrays of equal shape); returns (east_m, north_m) of the same kind."""
        scalar = np.ndim(lat_deg) == 0 and np.ndim(lon_deg) == 0
        lat = np.asarray(lat_deg, dtype=np.float64)
        lon = np.asarray(lon_deg, dtype=np.float64)
        if self._zone is None:
            ok = np.isfinite(lat) & np.isfinite(lon)
            if not ok.any():
                raise ValueError("no finite position to choose the UTM zone from")
            i = int(np.argmax(ok.ravel()))
            self._set(*utm_zone(float(lat.ravel()[i]), float(lon.ravel()[i])))
        east, north = self._fwd.transform(lon, lat)
        if scalar:
            return float(east), float(north)
        return np.asarray(east, dtype=np.float64), np.asarray(north, dtype=np.float64)

    def from_utm(self, east_m: Any, north_m: Any) -> Any:
        """Inverse of `to_utm`: (lat_deg, lon_deg)."""
        if self._zone is None:
            raise ValueError("UTM zone not chosen yet (no fix projected)")
        scalar = np.ndim(east_m) == 0 and np.ndim(north_m) == 0
        lon, lat = self._inv.transform(np.asarray(east_m, dtype=np.float64), np.asarray(north_m, dtype=np.float64))
        if scalar:
            return float(lat), float(lon)
        return np.asarray(lat, dtype=np.float64), np.asarray(lon, dtype=np.float64)
