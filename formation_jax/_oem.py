"""CCSDS Orbit Ephemeris Messages (OEM) for a Trajectory, through the `oem` package.

GMAT, Orekit, STK and most flight-dynamics tools read and write OEM files, so a formation
propagated here can be compared there state by state. The file format itself is left to
the maintained `oem` package (install the `oem` extra); this module only maps a
`Trajectory` to ECI ephemerides and back.

One file per satellite: the `oem` package (like most readers) holds one object per
message, and a formation's leader and followers are separate objects.
"""

import datetime
import os
import pathlib
from typing import NamedTuple

import numpy as np

from ._body import EARTH, Body

_TIME_SCALES = ("UTC", "TAI", "TT", "TDB", "TCG", "TCB", "UT1")


def _require_oem():
    try:
        import astropy.time
        import oem
        import oem.components
    except ImportError as err:
        raise ImportError(
            "CCSDS OEM export/import needs the `oem` package (and astropy, which it "
            'installs): pip install "formation-jax[oem]"'
        ) from err
    return oem, astropy.time


class OemEphemeris(NamedTuple):
    """One satellite's ECI ephemeris read from an OEM file.

    **Fields:**

    - `object_name`, `object_id`: the file's OBJECT_NAME and OBJECT_ID.
    - `frame`, `center`, `time_system`: REF_FRAME, CENTER_NAME and TIME_SYSTEM.
    - `epoch`: ISO-8601 string (in `time_system`) of `ts = 0`.
    - `ts`: seconds since `epoch`, `(T,)`.
    - `position`: km, `(T, 3)`; `velocity`: km/s, `(T, 3)`.
    """

    object_name: str
    object_id: str
    frame: str
    center: str
    time_system: str
    epoch: str
    ts: np.ndarray
    position: np.ndarray
    velocity: np.ndarray


def _epoch(epoch, time_system, name="epoch"):
    _, atime = _require_oem()
    scale = time_system.lower()
    if isinstance(epoch, atime.Time):
        return atime.Time(getattr(epoch, scale), precision=6)
    if not isinstance(epoch, (str, datetime.datetime)):
        raise ValueError(
            f"{name} must be an ISO-8601 string, a datetime or an astropy Time, got {epoch!r}"
        )
    try:
        return atime.Time(epoch, scale=scale, precision=6)
    except ValueError as err:
        raise ValueError(f"{name} is not a valid date: {epoch!r} ({err})") from err


def write_oem(
    traj,
    directory: str | os.PathLike,
    epoch,
    *,
    frame: str = "EME2000",
    time_system: str = "UTC",
    center: str = "EARTH",
    names: list[str] | None = None,
    originator: str = "formation_jax",
    file_format: str = "kvn",
    body: Body = EARTH,
) -> list[pathlib.Path]:
    """Write a trajectory's leader and each follower as CCSDS OEM (version 2.0) files.

    The ECI states are those of `formation_jax` itself: the inertial frame the leader's
    initial state was given in. Nothing is transformed; `frame` only labels it
    (EME2000, GCRF, ICRF, TEME, ...), so pass the frame your initial state came from.

    **Arguments:**

    - `traj`: a `Trajectory` (from `propagate`), leader `(T, 6)`, followers `(T, N, 6)`
      or `(T, 6)`; `traj.ts` must increase strictly.
    - `directory`: folder for the files (created if needed).
    - `epoch`: the date of `ts = 0`: ISO-8601 string, `datetime.datetime` or
      `astropy.time.Time`, read in `time_system`.
    - `frame`: REF_FRAME label. `center`: CENTER_NAME.
    - `time_system`: one of UTC, TAI, TT, TDB, TCG, TCB, UT1 (elapsed seconds are SI
      seconds; in UTC a leap second inside the span is handled by astropy).
    - `names`: OBJECT_NAME of the leader then of each follower; default `LEADER`,
      `FOLLOWER_1`, ... They are also the file names (lower case, `.oem`).
    - `originator`: ORIGINATOR. `file_format`: `"kvn"` (text) or `"xml"`.
    - `body`: the central body the trajectory was propagated with.

    **Returns:** the paths written, leader first.

    Epochs are written to the microsecond and states with 15 significant digits
    (the `oem` package's formats): about 1e-11 km at LEO radii.
    """
    oem, atime = _require_oem()
    from oem.components import EphemerisSegment, HeaderSection, MetaDataSection

    if time_system.upper() not in _TIME_SCALES:
        raise ValueError(f"time_system must be one of {_TIME_SCALES}, got {time_system!r}")
    if file_format not in ("kvn", "xml"):
        raise ValueError(f"file_format must be 'kvn' or 'xml', got {file_format!r}")
    ts = np.asarray(traj.ts, dtype=np.float64)
    if ts.ndim != 1 or ts.size < 1 or np.any(np.diff(ts) <= 0):
        raise ValueError(f"traj.ts must be a strictly increasing 1-d array, got {ts}")
    if not bool(np.all(np.asarray(traj.succeeded))):
        raise ValueError("traj did not succeed (traj.succeeded is False); nothing to write")
    t0 = _epoch(epoch, time_system.upper())

    from ._frames import eci_from_leader

    r_l, v_l = (np.asarray(a, dtype=np.float64) for a in eci_from_leader(traj.leader, body))
    r_f, v_f = (np.asarray(a, dtype=np.float64) for a in traj.follower_eci(body))
    if r_f.ndim == 2:
        r_f, v_f = r_f[:, None], v_f[:, None]
    n = r_f.shape[1]
    if names is None:
        names = ["LEADER"] + [f"FOLLOWER_{k + 1}" for k in range(n)]
    if len(names) != n + 1 or len({s.lower() for s in names}) != n + 1:
        raise ValueError(
            f"names must hold {n + 1} distinct names (leader and {n} followers), got {names!r}"
        )
    states = [(r_l, v_l)] + [(r_f[:, k], v_f[:, k]) for k in range(n)]

    epochs = tuple(t0 + atime.TimeDelta(ts, format="sec"))
    created = atime.Time(datetime.datetime.now(datetime.timezone.utc), scale="utc")
    folder = pathlib.Path(directory)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, (r, v) in zip(names, states, strict=True):
        header = HeaderSection(
            {"CCSDS_OEM_VERS": "2.0", "CREATION_DATE": created.isot, "ORIGINATOR": originator}
        )
        meta = MetaDataSection(
            {
                "OBJECT_NAME": name,
                "OBJECT_ID": name,
                "CENTER_NAME": center,
                "REF_FRAME": frame,
                "TIME_SYSTEM": time_system.upper(),
                "START_TIME": epochs[0].isot,
                "STOP_TIME": epochs[-1].isot,
            }
        )
        columns = tuple(tuple(float(x) for x in col) for col in np.concatenate([r, v], -1).T)
        segment = EphemerisSegment(meta, (epochs, *columns))
        path = folder / f"{name.lower()}.oem"
        oem.OrbitEphemerisMessage(header, [segment]).save_as(path, file_format=file_format)
        paths.append(path)
    return paths


def read_oem(path: str | os.PathLike, epoch=None) -> OemEphemeris:
    """Read one satellite's ECI ephemeris from a CCSDS OEM file (KVN or XML).

    **Arguments:**

    - `path`: the file.
    - `epoch`: the date of `ts = 0` (ISO-8601 string, datetime or astropy Time, read in
      the file's TIME_SYSTEM); default the first state's epoch.

    **Returns:** an `OemEphemeris` (all segments of the file, in order).
    """
    oem, atime = _require_oem()
    message = oem.OrbitEphemerisMessage.open(path)
    segments = list(message.segments)
    meta = segments[0].metadata
    time_system = meta["TIME_SYSTEM"]
    if time_system.upper() not in _TIME_SCALES:
        raise ValueError(
            f"{path}: TIME_SYSTEM {time_system!r} is not one of {_TIME_SCALES}"
        )
    states = [s for seg in segments for s in seg.states]
    epochs = atime.Time([s.epoch for s in states])
    t0 = epochs[0] if epoch is None else _epoch(epoch, time_system.upper())
    ts = np.asarray((epochs - t0).sec, dtype=np.float64)
    if np.any(np.diff(ts) <= 0):
        raise ValueError(f"{path}: state epochs do not increase strictly")
    return OemEphemeris(
        object_name=meta["OBJECT_NAME"],
        object_id=meta["OBJECT_ID"],
        frame=meta["REF_FRAME"],
        center=meta["CENTER_NAME"],
        time_system=time_system,
        epoch=atime.Time(t0, precision=6).isot,
        ts=ts,
        position=np.stack([s.position for s in states]).astype(np.float64),
        velocity=np.stack([s.velocity for s in states]).astype(np.float64),
    )


def trajectory_from_oem(
    leader_path: str | os.PathLike,
    follower_paths: list[str | os.PathLike],
    epoch=None,
    *,
    body: Body = EARTH,
):
    """A `Trajectory` from OEM files of a leader and its followers (e.g. from
    `write_oem`, GMAT or Orekit).

    Every file must list the same epochs, frame and time system. The leader state and
    the followers' LVLH relative states are computed from the ECI states with
    `leader_from_eci` and `relative_from_eci`.

    **Arguments:**

    - `leader_path`: the leader's file; `follower_paths`: one file per follower.
    - `epoch`: the date of `ts = 0`; default the leader's first epoch.
    - `body`: central body for the conversions (J2 enters the LVLH frame rate).

    **Returns:** a `Trajectory` with leader `(T, 6)` and relative `(T, N, 6)`;
    `num_steps` is 0 (no solve was run).
    """
    import diffrax
    import jax.numpy as jnp

    from ._frames import leader_from_eci
    from ._propagate import Trajectory
    from ._relative import relative_from_eci

    if isinstance(follower_paths, (str, os.PathLike)):
        raise ValueError(
            f"follower_paths must be a list of paths, got the single path {follower_paths!r}"
        )
    lead = read_oem(leader_path, epoch)
    followers = [read_oem(p, lead.epoch) for p in follower_paths]
    for path, f in zip(follower_paths, followers, strict=True):
        if (f.frame, f.time_system) != (lead.frame, lead.time_system):
            raise ValueError(
                f"{path}: frame/time system {f.frame}/{f.time_system} differ from the "
                f"leader's {lead.frame}/{lead.time_system}"
            )
        if f.ts.shape != lead.ts.shape or np.max(np.abs(f.ts - lead.ts)) > 1e-6:
            raise ValueError(f"{path}: epochs differ from the leader's ({leader_path})")
    r_l, v_l = jnp.asarray(lead.position), jnp.asarray(lead.velocity)
    if followers:
        r_f = jnp.asarray(np.stack([f.position for f in followers], 1))
        v_f = jnp.asarray(np.stack([f.velocity for f in followers], 1))
        rel = relative_from_eci(r_l[:, None], v_l[:, None], r_f, v_f, body)
    else:
        rel = jnp.zeros((lead.ts.size, 0, 6))
    leader = np.array(leader_from_eci(r_l, v_l, body))
    # leader_from_eci gives raan and theta in (-pi, pi]; a propagated leader's grow
    # continuously, so unwrap them along time.
    leader[:, 3] = np.unwrap(leader[:, 3])
    leader[:, 5] = np.unwrap(leader[:, 5])
    return Trajectory(
        ts=jnp.asarray(lead.ts),
        leader=jnp.asarray(leader),
        relative=rel,
        num_steps=jnp.asarray(0),
        result=diffrax.RESULTS.successful,
    )
