"""GNSS parser (NMEA 0183 via pynmeagps, VectorNav ASCII) and UTM projector.

Known-good sentences are public examples (the classic NMEA reference sentences, a SiRF log, VectorNav manuals and
drivers) whose checksums are checked here independently with pynmeagps' own checksum routine.
"""

from __future__ import annotations

import calendar
import datetime as dt
import math
import random

import numpy as np
import pytest
from pynmeagps import GET, NMEAMessage
from pynmeagps.nmeahelpers import calc_checksum

from inertial_gateway.gnss import (
    MAX_LINE,
    GnssFix,
    GnssParser,
    Heading,
    UtmProjector,
    compass_to_enu,
    enu_to_compass,
    gps_to_utc,
    parse_log,
    utm_zone,
    vectornav_crc16,
)

# Classic reference sentences (NMEA 0183 examples reproduced in countless docs) and a SiRF receiver log.
GGA_CLASSIC = b"$GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,*47"
RMC_CLASSIC = b"$GPRMC,123519,A,4807.038,N,01131.000,E,022.4,084.4,230394,003.1,W*6A"
VTG_CLASSIC = b"$GPVTG,054.7,T,034.4,M,005.5,N,010.2,K*48"
HDT_CLASSIC = b"$GPHDT,123.456,T*32"
GSA_CLASSIC = b"$GPGSA,A,3,04,05,,09,12,,,24,,,,,2.5,1.3,2.1*39"
GSV_CLASSIC = b"$GPGSV,2,1,08,01,40,083,46,02,17,308,41,12,07,344,39,14,22,228,45*75"
SIRF_RMC = b"$GPRMC,092750.000,A,5321.6802,N,00630.3372,W,0.02,31.66,280511,,,A*43"
SIRF_GGA = b"$GPGGA,092750.000,5321.6802,N,00630.3372,W,1,8,1.03,61.7,M,55.2,M,,*76"
# VectorNav: $VNYMR from VN-100 drivers / manual examples, $VNINS from a VN-310 parser's documented example.
VNYMR_REAL = [
    b"$VNYMR,+100.949,-007.330,+000.715,-00.0049,-00.2449,+00.5397,-01.258,-00.100,-09.701,-00.000018,+00.001122,-00.000551*69",
    b"$VNYMR,+104.977,+004.548,-001.276,-00.8012,-02.7376,+01.0070,+00.837,+00.235,-10.414,-00.002081,-00.001151,+00.002113*61",
    b"$VNYMR,+029.694,+003.114,+115.116,+00.5800,+02.5299,-00.5768,+00.527,-09.024,+04.208,-00.002434,-00.003153,-00.000194*60",
    b"$VNYMR,+164.618,+022.062,-003.757,-00.3611,-00.0797,+00.2916,+03.553,+00.595,-08.826,+00.004000,-00.000843,+00.000141*64",
]
VNINS_REAL = (
    b"$VNINS,125176.941097,2332,8206,+082.014,+000.014,+001.063,+51.51992529,-000.11006359,+00089.216,"
    b"-000.001,-000.008,-000.125,03.9,01.2,0.10*65"
)
KNOT = 1852.0 / 3600.0


def sentence(content: str) -> bytes:
    """A sentence with its checksum computed by pynmeagps (independent of the module under test)."""
    return f"${content}*{calc_checksum(content)}".encode()


def crlf(*sentences: bytes) -> bytes:
    return b"".join(s + b"\r\n" for s in sentences)


def utc(*args: int, us: int = 0) -> float:
    return calendar.timegm(dt.datetime(*args).timetuple()) + us * 1e-6


def test_reference_checksums_are_valid() -> None:
    for s in [GGA_CLASSIC, RMC_CLASSIC, VTG_CLASSIC, HDT_CLASSIC, SIRF_GGA, SIRF_RMC, *VNYMR_REAL, VNINS_REAL]:
        content, cks = s[1:].decode().split("*")
        assert calc_checksum(content) == cks, s


def test_classic_rmc_then_gga_gives_one_fix_per_epoch_with_date() -> None:
    p = GnssParser("nmea")
    out = p.feed(crlf(RMC_CLASSIC, GGA_CLASSIC, GSA_CLASSIC, GSV_CLASSIC), t_host=0.0)
    assert len(out) == 1  # RMC gives the fix (no GGA seen yet); the GGA of the same epoch is a duplicate
    fix = out[0]
    assert isinstance(fix, GnssFix) and fix.source == "RMC"
    assert fix.t_utc_s == utc(1994, 3, 23, 12, 35, 19)
    assert fix.lat_deg == pytest.approx(48 + 7.038 / 60, abs=1e-9)
    assert fix.lon_deg == pytest.approx(11 + 31.0 / 60, abs=1e-9)
    assert fix.speed_m_s == pytest.approx(22.4 * KNOT)
    assert fix.course_deg == pytest.approx(84.4)
    assert fix.fix_quality == 1 and fix.valid
    st = p.stats
    assert st["duplicate_epochs"] == 1 and st["unsupported"] == 2 and st["sentences_ok"] == 2
    # next epoch: the GGA carries the fix, dated by the last RMC, with VTG speed
    gga2 = sentence("GPGGA,123520,4807.040,S,01131.002,W,2,09,1.1,546.0,M,46.9,M,,")
    out = p.feed(crlf(VTG_CLASSIC, gga2), t_host=1e9)  # t_host is not used once a date is known
    assert len(out) == 1
    f2 = out[0]
    assert isinstance(f2, GnssFix) and f2.source == "GGA"
    assert f2.t_utc_s == utc(1994, 3, 23, 12, 35, 20)
    assert f2.lat_deg == pytest.approx(-(48 + 7.040 / 60)) and f2.lon_deg == pytest.approx(-(11 + 31.002 / 60))
    assert (f2.fix_quality, f2.num_sv, f2.hdop, f2.alt_m) == (2, 9, 1.1, 546.0)
    assert f2.speed_m_s == pytest.approx(10.2 / 3.6) and f2.course_deg == pytest.approx(54.7)
    # a GGA without a preceding RMC/VTG has no speed
    gga3 = sentence("GPGGA,123521,4807.040,S,01131.002,W,2,09,1.1,546.0,M,46.9,M,,")
    (f3,) = p.feed(crlf(gga3))
    assert isinstance(f3, GnssFix) and f3.speed_m_s is None and f3.course_deg is None


def test_sirf_log_and_hdt() -> None:
    p = GnssParser("nmea")
    out = p.feed(crlf(SIRF_GGA, SIRF_RMC, HDT_CLASSIC), t_host=utc(2011, 5, 28, 9, 28))
    fix, hdg = out
    assert isinstance(fix, GnssFix) and fix.source == "GGA"
    assert fix.t_utc_s is None  # the GGA came before the stream's first date (the RMC after it): no time
    assert fix.lat_deg == pytest.approx(53 + 21.6802 / 60) and fix.lon_deg == pytest.approx(-(6 + 30.3372 / 60))
    assert (fix.num_sv, fix.hdop, fix.alt_m) == (8, 1.03, 61.7)
    assert fix.valid and fix.usable  # a measurement all the same: consumers time it by its arrival
    assert isinstance(hdg, Heading) and hdg.source == "HDT"
    assert hdg.yaw_enu == pytest.approx(math.radians(90 - 123.456))
    # the RMC dated the stream: the next GGA has its time
    (f2,) = p.feed(crlf(sentence("GPGGA,092751.000,5321.6802,N,00630.3372,W,1,8,1.03,61.7,M,55.2,M,,")))
    assert isinstance(f2, GnssFix) and f2.t_utc_s == utc(2011, 5, 28, 9, 27, 51)


@pytest.mark.parametrize("talker", ["GP", "GN", "GL", "GA", "GB", "BD"])
def test_pynmeagps_generated_stream(talker: str) -> None:
    """Sentences generated by pynmeagps for several talkers decode to the generated values."""
    rng = random.Random(7)
    start = dt.datetime(2024, 12, 31, 23, 59, 58, tzinfo=dt.UTC)
    stream = b""
    truth = []
    for k in range(6):  # crosses midnight and the new year
        t = start + dt.timedelta(seconds=0.5 * k)
        lat, lon = rng.uniform(-60, 60), rng.uniform(-179, 179)
        spd_kn, cog, hdg = rng.uniform(0, 40), rng.uniform(0, 359), rng.uniform(0, 359.9)
        hms = t.timetz().replace(tzinfo=None)
        rmc = NMEAMessage(
            talker,
            "RMC",
            GET,
            time=hms,
            status="A",
            lat=lat,
            NS="N" if lat >= 0 else "S",
            lon=lon,
            EW="E" if lon >= 0 else "W",
            spd=round(spd_kn, 2),
            cog=round(cog, 2),
            date=t.date(),
            posMode="A",
        )
        gga = NMEAMessage(
            talker,
            "GGA",
            GET,
            time=hms,
            lat=lat,
            NS="N" if lat >= 0 else "S",
            lon=lon,
            EW="E" if lon >= 0 else "W",
            quality=1,
            numSV=12,
            HDOP=0.8,
            alt=100.0 + k,
            altUnit="M",
            sep=47.0,
            sepUnit="M",
        )
        hdt = NMEAMessage(talker, "HDT", GET, headingT=round(hdg, 2), headingTu="T")
        stream += rmc.serialize() + gga.serialize() + hdt.serialize()
        truth.append((t.timestamp(), lat, lon, round(spd_kn, 2) * KNOT, round(hdg, 2)))
    p = GnssParser("nmea")
    out = p.feed(stream, t_host=0.0)
    fixes = [r for r in out if isinstance(r, GnssFix)]
    heads = [r for r in out if isinstance(r, Heading)]
    assert len(fixes) == 6 and len(heads) == 6
    assert p.stats["checksum_errors"] == 0 and p.stats["malformed"] == 0
    for fix, hd, (t, lat, lon, spd, hdg) in zip(fixes, heads, truth, strict=True):
        assert fix.t_utc_s == pytest.approx(t, abs=1e-6)
        assert fix.lat_deg == pytest.approx(lat, abs=1e-6) and fix.lon_deg == pytest.approx(lon, abs=1e-6)
        assert fix.speed_m_s == pytest.approx(spd, abs=1e-9)
        assert hd.yaw_enu == pytest.approx(compass_to_enu(hdg))
    assert fixes[0].source == "RMC" and all(f.source == "GGA" for f in fixes[1:])
    assert fixes[-1].t_utc_s - fixes[0].t_utc_s == pytest.approx(2.5, abs=1e-6)


def test_corrupted_checksum_and_fields_are_counted_and_skipped() -> None:
    bad_cks = GGA_CLASSIC[:-2] + b"48"
    flipped = GGA_CLASSIC.replace(b"4807.038", b"4807.039")  # payload changed, checksum kept
    bad_lat = sentence("GPGGA,123519,48X7.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,")
    out_of_range = sentence("GPGGA,123519,9907.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,")
    bad_hex = GGA_CLASSIC[:-2] + b"G7"
    no_cks = GGA_CLASSIC[:-3]
    p = GnssParser("nmea")
    out = p.feed(crlf(bad_cks, flipped, bad_lat, out_of_range, bad_hex, no_cks, GGA_CLASSIC), t_host=utc(1994, 3, 23))
    assert len(out) == 1 and isinstance(out[0], GnssFix) and out[0].lat_deg == pytest.approx(48.1173)
    st = p.stats
    assert st["checksum_errors"] == 2
    assert st["malformed"] == 3
    assert st["no_checksum"] == 1
    assert st["sentences_ok"] == 1


def test_no_fix_gga_and_truncated_lines() -> None:
    no_fix = sentence("GPGGA,123519,,,,,0,00,99.99,,,,,,")
    p = GnssParser("nmea")
    (fix,) = p.feed(crlf(no_fix), t_host=utc(2024, 1, 1, 12))
    assert isinstance(fix, GnssFix)
    assert fix.fix_quality == 0 and fix.lat_deg is None and not fix.valid and fix.hdop == 99.99
    # a line cut off by a new sentence (lost line end) and a line cut short before its line end
    cut = GGA_CLASSIC[:30]
    out = p.feed(cut + SIRF_GGA + b"\r\n" + cut + b"\r\n" + HDT_CLASSIC + b"\r\n")
    assert [type(r) for r in out] == [GnssFix, Heading]
    assert p.stats["no_checksum"] == 1 and p.stats["bytes_skipped"] == len(cut)


def test_garbage_without_newlines_keeps_memory_bounded() -> None:
    rng = random.Random(1)
    p = GnssParser("nmea")
    total = 0
    for _ in range(200):
        chunk = bytes(rng.choice(b"abcdefghijklmnopqrstuvwxyz0123456789,.$*") for _ in range(5000))
        p.feed(chunk)
        total += len(chunk)
        assert len(p._buf) <= MAX_LINE
    st = p.stats
    assert st["too_long"] > 0 and st["lines"] == 0
    assert st["bytes_skipped"] >= total - MAX_LINE
    # still works afterwards
    out = p.feed(b"\r\n" + crlf(GGA_CLASSIC), t_host=utc(1994, 3, 23))
    assert len(out) == 1 and isinstance(out[0], GnssFix)


def test_random_garbage_between_sentences_never_raises_and_loses_nothing() -> None:
    rng = random.Random(2)
    good = [
        SIRF_GGA,
        HDT_CLASSIC,
        GSV_CLASSIC,
        sentence("GNGGA,092751.000,5321.6802,N,00630.3371,W,1,8,1.03,61.7,M,55.2,M,,"),
    ]
    stream = b""
    expected = 0
    for i in range(300):
        stream += bytes(rng.randrange(256) for _ in range(rng.randrange(0, 200))) + b"\r\n"
        s = good[i % len(good)]
        stream += s + b"\r\n"
        expected += s is not GSV_CLASSIC
    p = GnssParser("nmea")
    out = p.feed(stream, t_host=utc(2011, 5, 28, 9))
    assert len(out) >= expected  # garbage lines may by chance hold nothing valid; the good ones all decode
    assert sum(isinstance(r, Heading) for r in out) == 75
    assert sum(isinstance(r, GnssFix) and r.valid for r in out) == 150


def test_chunk_split_invariance() -> None:
    stream = (
        crlf(GGA_CLASSIC, RMC_CLASSIC, VTG_CLASSIC, b"junk$GP", HDT_CLASSIC, GSV_CLASSIC)
        + b"# c\n"
        + crlf(
            sentence("GPGGA,123520,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,"),
            sentence("GNRMC,123520,A,4807.038,N,01131.000,E,022.4,084.4,230394,003.1,W"),
        )
    )
    whole = GnssParser("nmea")
    ref = whole.feed(stream, t_host=utc(1994, 3, 23, 12))
    assert len(ref) == 3
    for cut in range(1, len(stream)):
        p = GnssParser("nmea")
        got = p.feed(stream[:cut], t_host=utc(1994, 3, 23, 12)) + p.feed(stream[cut:], t_host=utc(1994, 3, 23, 12))
        assert got == ref, cut
        assert p.stats == whole.stats
    rng = random.Random(3)
    for _ in range(50):
        p = GnssParser("nmea")
        got, i = [], 0
        while i < len(stream):
            n = rng.randrange(1, 40)
            got += p.feed(stream[i : i + n], t_host=utc(1994, 3, 23, 12))
            i += n
        assert got == ref


def test_undated_gga_has_no_time_whatever_the_host_clock() -> None:
    gga_late = sentence("GPGGA,235959.90,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,")
    gga_next = sentence("GPGGA,000000.40,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,")
    rmc_nodate = sentence("GPRMC,000000.60,A,4807.038,N,01131.000,E,022.4,084.4,,003.1,W")
    # a GGA-only stream (and an RMC without its date field) never takes the host's date
    for t_host in (None, 0.0, utc(2024, 5, 1, 0, 0, 0, us=300_000)):
        p = GnssParser("nmea")
        out = p.feed(crlf(gga_late, gga_next, rmc_nodate), t_host=t_host)
        assert [r.t_utc_s for r in out if isinstance(r, GnssFix)] == [None, None]
        assert all(isinstance(r, GnssFix) and r.usable for r in out)
    # ZDA dates the stream; across midnight the day follows on
    p = GnssParser("nmea")
    (f0,) = p.feed(crlf(gga_late))
    assert isinstance(f0, GnssFix) and f0.t_utc_s is None
    assert p.feed(crlf(sentence("GPZDA,235959.95,30,04,2024,00,00"))) == []
    (f1,) = p.feed(crlf(gga_next))
    assert isinstance(f1, GnssFix) and f1.t_utc_s == pytest.approx(utc(2024, 5, 1, 0, 0, 0, us=400_000))
    assert p.stats["sentences_ok"] == 3 and p.stats["unsupported"] == 0
    # an RMC with its date, then GGAs across midnight
    p = GnssParser("nmea")
    rmc = sentence("GPRMC,235959.80,A,4807.038,N,01131.000,E,022.4,084.4,300424,003.1,W")
    out = p.feed(crlf(rmc, gga_late, gga_next))
    assert [r.t_utc_s for r in out if isinstance(r, GnssFix)] == pytest.approx(
        [
            utc(2024, 4, 30, 23, 59, 59, us=800_000),
            utc(2024, 4, 30, 23, 59, 59, us=900_000),
            utc(2024, 5, 1, 0, 0, 0, us=400_000),
        ]
    )
    # a fixed date given to the parser dates the fixes before the first dated sentence
    p = GnssParser("nmea", date=dt.date(2020, 2, 29))
    (f,) = p.feed(crlf(gga_late), t_host=0.0)
    assert isinstance(f, GnssFix) and f.t_utc_s == pytest.approx(utc(2020, 2, 29, 23, 59, 59, us=900_000))
    # a ZDA with an impossible date is malformed and dates nothing
    p = GnssParser("nmea")
    (f,) = p.feed(crlf(sentence("GPZDA,120000.00,31,02,2024,00,00"), gga_late))
    assert p.stats["malformed"] == 1 and isinstance(f, GnssFix) and f.t_utc_s is None


@pytest.mark.parametrize("quality", range(9))
def test_gga_quality_6_7_8_are_not_measurements(quality: int) -> None:
    gga = sentence(f"GPGGA,123519,4807.038,N,01131.000,E,{quality},08,0.9,545.4,M,46.9,M,,")
    (fix,) = GnssParser("nmea", date=dt.date(1994, 3, 23)).feed(crlf(gga))
    assert isinstance(fix, GnssFix) and fix.fix_quality == quality
    assert fix.valid == (quality > 0)  # a position is there ...
    assert fix.usable == (quality in (1, 2, 3, 4, 5))  # ... but 6 estimated, 7 manual, 8 simulator are not fixes
    assert fix.to_dict()["usable"] == fix.usable  # decode shows it


@pytest.mark.parametrize(("mode", "quality", "usable"), [
    ("A", 1, True), ("D", 2, True), ("P", 3, True), ("R", 4, True), ("F", 5, True),
    ("E", 6, False), ("M", 7, False), ("S", 8, False), ("N", 0, False),
])  # fmt: skip
def test_rmc_modes_e_m_s_n_are_not_measurements(mode: str, quality: int, usable: bool) -> None:
    rmc = sentence(f"GPRMC,092750.000,A,5321.6802,N,00630.3372,W,0.02,31.66,280511,,,{mode}")
    (fix,) = GnssParser("nmea").feed(crlf(rmc))
    assert isinstance(fix, GnssFix) and fix.source == "RMC"
    assert (fix.fix_quality, fix.usable) == (quality, usable)
    assert fix.t_utc_s == utc(2011, 5, 28, 9, 27, 50)
    # status V (void) is no fix whatever the mode
    (void,) = GnssParser("nmea").feed(crlf(sentence(f"GPRMC,092750.000,V,5321.6802,N,00630.3372,W,,,280511,,,{mode}")))
    assert isinstance(void, GnssFix) and void.fix_quality == 0 and not void.usable


def test_comments_and_time_prefixed_log() -> None:
    gga2 = sentence("GPGGA,123520,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,")
    log = b"# gpsd log\n# Date: 1994-03-23\n\n" + RMC_CLASSIC + b"\n12.5," + GGA_CLASSIC + b"\n13.0 , " + HDT_CLASSIC
    log += b"\n" + gga2 + b"\n"
    items = parse_log(log, "nmea")
    assert [(t, type(r).__name__) for t, r in items] == [(None, "GnssFix"), (13.0, "Heading"), (None, "GnssFix")]
    assert items[2][1].t_utc_s == utc(1994, 3, 23, 12, 35, 20)
    p = GnssParser("nmea")
    p.feed(log, t_host=0.0)
    assert p.stats["comments"] == 2 and p.stats["garbage"] == 0


def test_ths_heading() -> None:
    p = GnssParser("nmea")
    out = p.feed(crlf(sentence("GNTHS,270.00,A"), sentence("GNTHS,10.0,V")))
    assert len(out) == 1 and isinstance(out[0], Heading) and out[0].source == "THS"
    assert out[0].yaw_enu == pytest.approx(-math.pi)  # west; [-pi, pi)


def _crc16_vectornav_reference(data: bytes) -> int:
    """VectorNav's own byte-wise formulation of its 16-bit CRC (from its programming library), as an oracle."""
    crc = 0
    for b in data:
        crc = ((crc >> 8) | (crc << 8)) & 0xFFFF
        crc ^= b
        crc ^= (crc & 0xFF) >> 4
        crc ^= (crc << 12) & 0xFFFF
        crc ^= ((crc & 0xFF) << 5) & 0xFFFF
    return crc


def test_vectornav_crc16() -> None:
    assert vectornav_crc16(b"123456789") == 0x31C3  # CRC-16/XMODEM check value
    rng = random.Random(4)
    for _ in range(200):
        data = bytes(rng.randrange(256) for _ in range(rng.randrange(0, 80)))
        assert vectornav_crc16(data) == _crc16_vectornav_reference(data)


def test_vectornav_ymr_ins_gps_and_crc_forms() -> None:
    p = GnssParser("vectornav")
    out = p.feed(crlf(*VNYMR_REAL))
    assert [h.source for h in out] == ["VNYMR"] * 4
    for h, yaw in zip(out, (100.949, 104.977, 29.694, 164.618), strict=True):
        assert isinstance(h, Heading) and h.yaw_enu == pytest.approx(math.radians(90 - yaw))
    fix, hdg = p.feed(crlf(VNINS_REAL))
    assert isinstance(fix, GnssFix) and isinstance(hdg, Heading)
    # GPS week 2332 starts 2024-09-15; 125176.941097 s into it, minus 18 leap seconds
    assert fix.t_utc_s == pytest.approx(utc(2024, 9, 16, 10, 45, 58, us=941097), abs=1e-6)
    assert (fix.lat_deg, fix.lon_deg, fix.alt_m, fix.fix_quality) == (51.51992529, -0.11006359, 89.216, 1)
    assert fix.speed_m_s == pytest.approx(math.hypot(0.001, 0.008))
    assert hdg.yaw_enu == pytest.approx(math.radians(90 - 82.014)) and hdg.t_utc_s == fix.t_utc_s
    # 16-bit CRC form, INS not tracking (mode 0, no GNSS fix): a fix with quality 0 and no heading
    body = b"VNINS,125177.941097,2332,0000,+082.014,+000.014,+001.063,+51.51992529,-000.11006359,+00089.216,-000.001,-000.008,-000.125,03.9,01.2,0.10"
    good16 = b"$" + body + b"*%04X" % _crc16_vectornav_reference(body)
    bad16 = b"$" + body + b"*%04X" % (_crc16_vectornav_reference(body) ^ 0x0100)
    out = p.feed(crlf(good16, bad16))
    assert len(out) == 1 and isinstance(out[0], GnssFix) and out[0].fix_quality == 0
    gps_body = "VNGPS,342123.000000,2100,3,09,+37.38670000,-121.97430000,+00013.600,+001.000,+000.000,-000.100,+003.1,+004.2,+006.0,+000.50,1.0E-08"
    (g,) = p.feed(crlf(sentence(gps_body)))
    assert isinstance(g, GnssFix) and g.source == "VNGPS" and g.num_sv == 9 and g.fix_quality == 1
    assert g.t_utc_s == pytest.approx(gps_to_utc(2100, 342123.0)) and g.course_deg == pytest.approx(0.0)
    st = p.stats
    assert st["checksum_errors"] == 1 and st["sentences_ok"] == 7
    # NMEA sentences are not VectorNav's, and vice versa
    assert p.feed(crlf(GGA_CLASSIC)) == [] and p.stats["unsupported"] == 1
    q = GnssParser("nmea")
    assert q.feed(crlf(VNYMR_REAL[0])) == [] and q.stats["unsupported"] == 1
    # a VNYMR with the wrong field count is malformed
    assert p.feed(crlf(sentence("VNYMR,+010.0"))) == [] and p.stats["malformed"] == 1


def test_gps_to_utc_leap_seconds() -> None:
    assert gps_to_utc(0, 0.0) == utc(1980, 1, 6)
    # 2017-01-01T00:00:00 UTC = GPS week 1930, tow 18 + 0 (GPS ahead by 18 s after the last leap second)
    assert gps_to_utc(1930, 18.0) == utc(2017, 1, 1)


def test_yaw_conversion() -> None:
    assert compass_to_enu(0.0) == pytest.approx(math.pi / 2)  # north
    assert compass_to_enu(90.0) == pytest.approx(0.0)  # east
    assert compass_to_enu(180.0) == pytest.approx(-math.pi / 2)  # south
    assert compass_to_enu(270.0) == pytest.approx(-math.pi)  # west, wrapped into [-pi, pi)
    rng = random.Random(5)
    for _ in range(100):
        hdg = rng.uniform(-720, 720)
        yaw = compass_to_enu(hdg)
        assert -math.pi <= yaw < math.pi
        # the direction vector (east, north) agrees: compass (sin h, cos h) == ENU (cos yaw, sin yaw)
        assert math.cos(yaw) == pytest.approx(math.sin(math.radians(hdg)), abs=1e-12)
        assert math.sin(yaw) == pytest.approx(math.cos(math.radians(hdg)), abs=1e-12)
        assert enu_to_compass(yaw) == pytest.approx(hdg % 360.0, abs=1e-9) or abs(hdg % 360.0 - 360) < 1e-9


def _meridian_arc_m(lat_deg: float) -> float:
    """WGS84 meridian arc length from the equator (Helmert's series), an independent check of the projection."""
    a, f = 6378137.0, 1 / 298.257223563
    n = f / (2 - f)
    phi = math.radians(lat_deg)
    big_a = a / (1 + n) * (1 + n**2 / 4 + n**4 / 64)
    return big_a * (
        phi
        - (3 * n / 2 - 9 * n**3 / 16) * math.sin(2 * phi)
        + (15 * n**2 / 16 - 15 * n**4 / 32) * math.sin(4 * phi)
        - (35 * n**3 / 48) * math.sin(6 * phi)
        + (315 * n**4 / 512) * math.sin(8 * phi)
    )


def test_utm_zone_selection() -> None:
    assert utm_zone(52.0, 15.0) == (33, True)
    assert utm_zone(-33.87, 151.21) == (56, False)  # Sydney
    assert utm_zone(60.0, 5.0) == (32, True)  # Norway exception (would be 31)
    assert utm_zone(78.0, 15.0) == (33, True)  # Svalbard
    assert utm_zone(78.0, 8.0) == (31, True)
    assert utm_zone(78.0, 25.0) == (35, True)
    assert utm_zone(0.0, -180.0) == (1, True) and utm_zone(0.0, 179.99) == (60, True)


def test_utm_projector() -> None:
    proj = UtmProjector()
    assert proj.zone is None and proj.describe() == "unset"
    e, n = proj.to_utm(52.0, 15.0)
    assert (proj.zone, proj.north, proj.epsg) == (33, True, 32633)
    # on the central meridian: easting 500 km, northing 0.9996 x the meridian arc
    assert e == pytest.approx(500000.0, abs=1e-3)
    assert n == pytest.approx(0.9996 * _meridian_arc_m(52.0), abs=1e-3)
    # the zone is kept when the track crosses into zone 34
    e2, _ = proj.to_utm(52.0, 21.5)
    assert proj.zone == 33 and e2 > 900_000
    lat, lon = proj.from_utm(e2, _)
    assert lat == pytest.approx(52.0, abs=1e-9) and lon == pytest.approx(21.5, abs=1e-9)
    # vectorised
    lats = np.linspace(51.9, 52.1, 7)
    lons = np.linspace(14.9, 15.3, 7)
    east, north = proj.to_utm(lats, lons)
    assert east.shape == (7,)
    for i in range(7):
        assert (east[i], north[i]) == pytest.approx(proj.to_utm(float(lats[i]), float(lons[i])))
    south = UtmProjector()
    e, n = south.to_utm(np.array([np.nan, -33.87]), np.array([np.nan, 151.21]))
    assert (south.zone, south.north, south.epsg) == (56, False, 32756)
    assert 0 < n[1] < 10_000_000 and np.isnan(e[0])
    with pytest.raises(ValueError):
        UtmProjector(zone=61)
