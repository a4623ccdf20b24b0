"""The clip dataset on disk: one zarr (v2) store in the layout of Diffusion Policy's ReplayBuffer.

    data/<key>          per-frame arrays concatenated over episodes along axis 0
    meta/episode_ends   int64, exclusive end row of each episode
    meta/.zattrs        {"episodes": [per-episode info], "stats": dataset-wide normalization statistics}
    /.zattrs            format name/version, resolution, rate, action definition, key documentation

Appending is crash-safe: rows are written first, then `episode_ends`, and the episode becomes part of the
store only when meta/.zattrs (an atomic file replace) lists it. Rows past the last committed episode are
ignored by readers and truncated by the next writer, so an interrupt never leaves a half-written episode.
Creation is atomic (built in a temporary folder, then renamed into place). Writers of one store serialize
their commits with an exclusive `fcntl.flock` on `<store>/.lock`; readers take no lock.
See docs/dataset_format.md.
"""
from __future__ import annotations

import contextlib
import fcntl
import itertools
import json
import math
import os
import shutil
import socket
import sys
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numcodecs
import numpy as np
import zarr

FORMAT = 'rodyn_clips'
FORMAT_VERSION = 1

# Keys every store has, with dtype and per-frame shape (None = image height/width).
REQUIRED_KEYS: dict[str, tuple[str, tuple]] = {
    'rgb': ('uint8', (None, None, 3)),
    'depth': ('float32', (None, None)),
    'robot_mask': ('uint8', (None, None)),
    'robot_mask_valid': ('bool', ()),
    'object_mask': ('uint8', (None, None)),
    'object_mask_valid': ('bool', ()),
    'ee_pose': ('float32', (7,)),
    'gripper': ('float32', ()),
    'action': ('float32', (8,)),
    'timestamp': ('int64', ()),
    'intrinsics': ('float32', (4,)),
}
KEY_DOCS = {
    'rgb': 'uint8 (T,H,W,3) RGB',
    'depth': 'float32 (T,H,W) metres, NaN = invalid',
    'robot_mask': 'uint8 (T,H,W) 1 = robot; only meaningful where robot_mask_valid',
    'robot_mask_valid': 'bool (T,) the frame has a robot mask',
    'object_mask': 'uint8 (T,H,W) 1 = manipulated object; only meaningful where object_mask_valid',
    'object_mask_valid': 'bool (T,) the frame has an object mask',
    'ee_pose': 'float32 (T,7) x,y,z (m), qx,qy,qz,qw of the end effector; quaternions sign-continuous',
    'gripper': 'float32 (T,) gripper joint value as recorded',
    'action': 'float32 (T,8), see attrs action_definition',
    'timestamp': 'int64 (T,) nanoseconds, header stamp of the colour frame',
    'intrinsics': 'float32 (T,4) fx, fy, cx, cy at the stored resolution',
}
LOW_DIM_STATS_KEYS = ('ee_pose', 'gripper', 'action')
_COMPRESSOR = numcodecs.Blosc(cname='zstd', clevel=3, shuffle=numcodecs.Blosc.BITSHUFFLE)


@dataclass
class EpisodeData:
    """One episode ready to append: per-frame arrays (same length) and its info (provenance, report)."""

    arrays: dict[str, np.ndarray]
    info: dict[str, Any]


class ClipStoreError(RuntimeError):
    """The store is missing, inconsistent, or incompatible with what is being appended."""


class DamagedStoreError(ClipStoreError):
    """Committed rows that cannot be read: a chunk file is missing, truncated or does not decode."""

    def __init__(self, store: Path, array: str, start: int, stop: int, why: str, episode: int | None = None):
        self.store, self.array, self.start, self.stop, self.why = store, array, start, stop, why
        self.episode = episode
        super().__init__(str(self))

    def __str__(self) -> str:
        ep = f'episode {self.episode}, ' if self.episode is not None else ''
        return (f'{self.store}: {ep}frames {self.start}..{self.stop - 1} of {self.array} cannot be read '
                f'({self.why}); the store is damaged')


class StoreBusyError(ClipStoreError):
    """Another process held the store's write lock for longer than the lock timeout."""


LOCK_FILE = '.lock'
DEFAULT_LOCK_TIMEOUT_S = 600.0
# Low-dimensional keys that must be finite (a NaN / inf there poisons the statistics and the model).
FINITE_KEYS = ('ee_pose', 'gripper', 'action', 'intrinsics')


class StoreLock:
    """Exclusive write lock of one store: `fcntl.flock` on `<store>/.lock`, which names the holder.

    `acquire` waits up to `timeout_s` (0 = fail at once), then raises StoreBusyError naming the PID, host
    and command of the holder. The kernel drops the lock when its holder dies, so a killed writer never
    leaves the store locked.
    """

    def __init__(self, store_path: Path, timeout_s: float = DEFAULT_LOCK_TIMEOUT_S):
        self.store_path = store_path
        self.path = store_path / LOCK_FILE
        self.timeout_s = float(timeout_s)
        self._fd: int | None = None

    def holder(self) -> str:
        try:
            info = json.loads(self.path.read_text() or '{}')
        except (OSError, ValueError):
            info = {}
        if not isinstance(info, dict) or 'pid' not in info:
            return 'another process (holder unknown)'
        return (f'PID {info.get("pid")} ({info.get("host", "?")}: {info.get("command", "?")}, since '
                f'{info.get("since", "?")})')

    def acquire(self) -> None:
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        deadline = time.monotonic() + self.timeout_s
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() >= deadline:
                    holder = self.holder()
                    os.close(fd)
                    raise StoreBusyError(
                        f'store {self.store_path} is in use by {holder}; waited {self.timeout_s:g} s for its '
                        'write lock. Wait for that conversion to finish, or write to a separate store (a '
                        'reader takes several stores as one dataset)') from None
                time.sleep(0.05)
        info = {'pid': os.getpid(), 'host': socket.gethostname(), 'command': ' '.join(sys.argv)[:200],
                'since': time.strftime('%Y-%m-%dT%H:%M:%S')}
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(info).encode(), 0)
        self._fd = fd

    def release(self) -> None:
        if self._fd is not None:
            with contextlib.suppress(OSError):
                os.ftruncate(self._fd, 0)
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None


# Metadata limits of the validating reader: far above what the writer produces (a .zarray is ~400 bytes,
# meta/.zattrs ~3 KB per episode, an image chunk 16 frames), they refuse damage before anything is allocated.
MAX_ATTRS_BYTES = 1 << 20            # .zgroup, .zarray, /.zattrs
MAX_META_ATTRS_BYTES = 256 << 20     # meta/.zattrs (episode list + statistics)
MAX_CHUNK_BYTES = 256 << 20          # one decompressed chunk
MAX_RESOLUTION = 4096


def _read_json(store: Path, name: str, limit: int) -> dict[str, Any]:
    """One metadata file of the store, parsed strictly: a mapping, or ClipStoreError naming the file."""
    path = store / name
    try:
        size = path.stat().st_size
        if not path.is_file():
            raise ClipStoreError(f'{store}: {name} is not a regular file; the store is damaged')
        if size > limit:
            raise ClipStoreError(f'{store}: {name} is {size:,} bytes, more than the {limit:,} this reader '
                                 'accepts; the store is damaged')
        text = path.read_bytes().decode('utf-8')
        value = json.loads(text)
    except FileNotFoundError:
        raise ClipStoreError(f'{store}: {name} is missing; the store is damaged') from None
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise ClipStoreError(f'{store}: {name} is not valid JSON ({type(exc).__name__}: {str(exc)[:120]}); '
                             'the store is damaged') from None
    except OSError as exc:
        raise ClipStoreError(f'{store}: {name} cannot be read: {exc.strerror or exc}') from None
    if not isinstance(value, dict):
        raise ClipStoreError(f'{store}: {name} must hold a JSON object, got {type(value).__name__}; the store '
                             'is damaged')
    return value


def _check_root_attrs(store: Path, attrs: dict[str, Any]) -> dict[str, Any]:
    if attrs.get('format') != FORMAT:
        raise ClipStoreError(f'{store}: format is {attrs.get("format")!r}, expected {FORMAT!r}')
    if attrs.get('format_version') != FORMAT_VERSION:
        raise ClipStoreError(f'{store}: format_version {attrs.get("format_version")}, this code reads '
                             f'{FORMAT_VERSION}')
    res = attrs.get('resolution')
    if (not isinstance(res, list) or len(res) != 2 or not all(type(v) is int and 1 <= v <= MAX_RESOLUTION
                                                               for v in res)):
        raise ClipStoreError(f'{store}: .zattrs resolution must be [width, height], each in [1, '
                             f'{MAX_RESOLUTION}], got {res!r}')
    rate = attrs.get('rate_hz')
    if isinstance(rate, bool) or not isinstance(rate, (int, float)) or not (math.isfinite(rate) and rate > 0):
        raise ClipStoreError(f'{store}: .zattrs rate_hz must be a finite number > 0, got {rate!r}')
    names = attrs.get('action_names')
    if not isinstance(names, list) or not all(isinstance(v, str) for v in names):
        raise ClipStoreError(f'{store}: .zattrs action_names must be a list of strings, got {names!r}')
    return attrs


def _check_zarray(store: Path, name: str, meta: dict[str, Any], expected: tuple[str, tuple] | None,
                  resolution: tuple[int, int] | None) -> None:
    """A `.zarray` that zarr can open and that fits the layout, before any chunk is allocated."""
    def bad(why: str) -> ClipStoreError:
        return ClipStoreError(f'{store}: {name}/.zarray {why}; the store is damaged')

    shape, chunks = meta.get('shape'), meta.get('chunks')
    if meta.get('zarr_format') != 2:
        raise bad(f'has zarr_format {meta.get("zarr_format")!r}, expected 2')
    for label, value, low in (('shape', shape, 0), ('chunks', chunks, 1)):
        if (not isinstance(value, list) or not value or
                not all(type(v) is int and low <= v < 2 ** 62 for v in value)):
            raise bad(f'{label} must be a non-empty list of integers >= {low}, got {str(value)[:80]}')
    if len(shape) != len(chunks):
        raise bad(f'shape {shape} and chunks {chunks} differ in length')
    try:
        dtype = np.dtype(meta.get('dtype'))
    except (TypeError, ValueError):
        raise bad(f'dtype {meta.get("dtype")!r} is not a numpy dtype') from None
    if dtype.hasobject or dtype.fields is not None or dtype.itemsize == 0:
        raise bad(f'dtype {meta.get("dtype")!r} is not a plain numeric type')
    comp = meta.get('compressor')
    if comp is not None:
        try:
            numcodecs.get_codec(dict(comp))
        except (TypeError, ValueError, KeyError) as exc:
            raise bad(f'compressor {str(comp)[:80]} is not usable ({exc})') from None
    if meta.get('filters') is not None:
        raise bad(f'has filters {str(meta.get("filters"))[:80]}; clip stores have none')
    if meta.get('order') not in ('C', 'F'):
        raise bad(f'order {meta.get("order")!r} is not C or F')
    chunk_bytes = math.prod(chunks) * dtype.itemsize
    if chunk_bytes > MAX_CHUNK_BYTES:
        raise bad(f'chunks {chunks} of {dtype} are {chunk_bytes:,} bytes each, more than the limit of '
                  f'{MAX_CHUNK_BYTES:,}')
    if expected is not None:
        want_dtype, frame = expected
        if dtype != np.dtype(want_dtype):
            raise bad(f'dtype is {dtype}, expected {np.dtype(want_dtype)}')
        if resolution is not None:
            w, h = resolution
            want = tuple(h if i == 0 and v is None else w if v is None else v for i, v in enumerate(frame))
        else:
            want = frame
        if tuple(shape[1:]) != want:
            raise bad(f'per-frame shape is {tuple(shape[1:])}, the store\'s resolution needs {want}')


def _listed_arrays(store: Path) -> list[str]:
    """The array folders under data/ (each must hold a .zarray)."""
    try:
        return sorted(p.name for p in (store / 'data').iterdir() if p.is_dir() and not p.name.startswith('.'))
    except OSError as exc:
        raise ClipStoreError(f'{store}: data/ cannot be listed: {exc.strerror or exc}') from None


class CheckedArray:
    """The committed rows of one array, read through zarr with the checks zarr does not make: every chunk a
    read touches must exist (zarr silently returns its fill value, zeros, for a missing one), and a chunk
    that does not decompress is a DamagedStoreError naming the store, the array and the frames."""

    def __init__(self, store: Path, name: str, arr: Any, rows: int):
        self.store, self.name, self.zarr = store, name, arr
        self.shape = (int(rows), *arr.shape[1:])
        self.dtype, self.chunks = arr.dtype, arr.chunks

    def __len__(self) -> int:
        return self.shape[0]

    @property
    def ndim(self) -> int:
        return len(self.shape)

    def __getitem__(self, index: Any) -> np.ndarray:
        rest: tuple = ()
        if isinstance(index, tuple):
            index, rest = (index[0], index[1:]) if index else (slice(None), ())
        n = self.shape[0]
        if isinstance(index, slice):
            start, stop, step = index.indices(n)
            if step != 1:
                raise IndexError(f'{self.name}: only contiguous row slices are supported')
            stop = max(start, stop)
            rows: Any = slice(start, stop)
        else:
            start = int(index)
            if start < 0:
                start += n
            if not 0 <= start < n:
                raise IndexError(f'row {index} out of range [0, {n}) of {self.name}')
            stop, rows = start + 1, start
        self.require_chunks(start, stop)
        try:
            return self.zarr[(rows, *rest)]
        except (RuntimeError, ValueError) as exc:   # blosc: 'error during blosc decompression', a short chunk
            raise DamagedStoreError(self.store, self.name, start, stop, str(exc)) from exc

    def require_chunks(self, start: int, stop: int) -> None:
        """DamagedStoreError unless every chunk file holding rows [start, stop) exists."""
        if stop <= start:
            return
        c0 = self.chunks[0]
        grid = [range(start // c0, (stop - 1) // c0 + 1)]
        grid += [range(-(-s // c)) for s, c in zip(self.shape[1:], self.chunks[1:])]
        store = self.zarr.chunk_store
        for idx in itertools.product(*grid):
            key = self.zarr._chunk_key(idx)
            if key not in store:
                lo, hi = max(start, idx[0] * c0), min(stop, (idx[0] + 1) * c0)
                raise DamagedStoreError(self.store, self.name, lo, hi,
                                        f'chunk file {key} is missing; zarr would read it as zeros')


def _is_image_key(shape: tuple) -> bool:
    return len(shape) >= 2


class EpisodeRows:
    """Episode access shared by one store and several read as one: needs `n_episodes`, `episode_ends`
    (cumulative row ends), `data` (key -> row-indexable array) and `keys`."""

    def episode_slice(self, i: int) -> slice:
        if not 0 <= i < self.n_episodes:
            raise IndexError(f'episode {i} out of range [0, {self.n_episodes})')
        start = int(self.episode_ends[i - 1]) if i > 0 else 0
        return slice(start, int(self.episode_ends[i]))

    def episode(self, i: int, keys: list[str] | None = None) -> dict[str, np.ndarray]:
        sl = self.episode_slice(i)
        try:
            return {k: self.data[k][sl] for k in (keys or self.keys)}
        except DamagedStoreError as exc:
            exc.episode = i
            raise


class ClipStore(EpisodeRows):
    """Read or append to a clip store. `mode='r'` never modifies the files."""

    def __init__(self, path: str | Path, mode: str = 'r', lock_timeout_s: float = DEFAULT_LOCK_TIMEOUT_S):
        self.path = Path(path)
        if mode not in ('r', 'a'):
            raise ValueError(f"mode must be 'r' or 'a', got {mode!r}")
        if not (self.path / '.zgroup').is_file():
            raise ClipStoreError(f'{self.path} is not a clip store (no zarr group there)')
        self.mode = mode
        self.root = self._zdata = self.meta = None
        self.data: dict[str, CheckedArray] = {}
        self._lock = StoreLock(self.path, lock_timeout_s) if mode == 'a' else None
        self._lock_depth = 0
        self._open()
        if mode == 'a':
            with self.writing():   # repairs what an interrupted writer left behind
                pass

    def _open(self) -> None:
        """(Re)read the store from disk: another process may have committed since.

        Every metadata file is parsed and checked here (`_read_json`, `_check_zarray`) before zarr sees it, so
        a damaged store is a ClipStoreError naming the file, never a decoder's traceback or a huge allocation."""
        self.attrs = _check_root_attrs(self.path, _read_json(self.path, '.zattrs', MAX_ATTRS_BYTES))
        for name in ('data', 'meta'):
            if not (self.path / name / '.zgroup').is_file():
                raise ClipStoreError(f'{self.path}: {name}/.zgroup is missing (not a clip store, or damaged)')
            _read_json(self.path, f'{name}/.zgroup', MAX_ATTRS_BYTES)
        try:   # attributes are read by _read_json above and in _load_meta, never through zarr's cache
            if self.root is None:
                self.root = zarr.open_group(str(self.path), mode='r' if self.mode == 'r' else 'r+')
                self._zdata = self.root['data']
                self.meta = self.root['meta']
        except (KeyError, ValueError, TypeError) as exc:
            raise ClipStoreError(f'{self.path}: cannot be opened as a zarr group: {exc}') from exc
        self._load_meta()

    # -- creation ----------------------------------------------------------------------------------------
    @classmethod
    def create(cls, path: str | Path, resolution: tuple[int, int], rate_hz: float,
               action_names: tuple[str, ...], action_definition: str, chunk_frames: int = 16,
               attrs: dict[str, Any] | None = None, lock_timeout_s: float = DEFAULT_LOCK_TIMEOUT_S) -> ClipStore:
        """A new, empty store; `resolution` is (width, height)."""
        path = Path(path)
        if path.exists():
            raise ClipStoreError(f'{path} already exists')
        path.parent.mkdir(parents=True, exist_ok=True)
        _remove_stale_builds(path)
        # Built beside its final place and renamed: a store either exists complete or not at all.
        tmp = path.parent / f'.{path.name}.creating-{os.getpid()}-{uuid.uuid4().hex[:8]}'
        try:
            root = zarr.open_group(str(tmp), mode='w')
            root.attrs.put({
                'format': FORMAT, 'format_version': FORMAT_VERSION,
                'resolution': [int(resolution[0]), int(resolution[1])], 'rate_hz': float(rate_hz),
                'action_names': list(action_names), 'action_definition': action_definition,
                'chunk_frames': int(chunk_frames), 'keys': KEY_DOCS, **(attrs or {}),
            })
            root.create_group('data')
            meta = root.create_group('meta')
            meta.zeros('episode_ends', shape=(0,), chunks=(1024,), dtype='int64', compressor=None)
            meta.attrs.put({'episodes': [], 'stats': {}})
        except OSError as exc:
            shutil.rmtree(tmp, ignore_errors=True)
            raise ClipStoreError(f'cannot create the clip store {path}: {exc.strerror or exc}'
                                 f'{_free_space(path.parent)}') from exc
        try:
            os.rename(tmp, path)
        except OSError as exc:   # another process created it first
            shutil.rmtree(tmp, ignore_errors=True)
            raise ClipStoreError(f'{path} already exists') from exc
        return cls(path, mode='a', lock_timeout_s=lock_timeout_s)

    @classmethod
    def open_or_create(cls, path: str | Path, lock_timeout_s: float = DEFAULT_LOCK_TIMEOUT_S,
                       **create_kwargs: Any) -> ClipStore:
        """Append to the store at `path`, creating it (atomically) if it does not exist yet."""
        path = Path(path)
        if path.is_dir() and not any(path.iterdir()):
            path.rmdir()   # an empty folder (e.g. made by hand) is not a store yet
        if not path.exists():
            try:
                return cls.create(path, lock_timeout_s=lock_timeout_s, **create_kwargs)
            except ClipStoreError:
                if not path.exists():
                    raise
        store = cls(path, mode='a', lock_timeout_s=lock_timeout_s)
        store.check_compatible(create_kwargs['resolution'], create_kwargs['rate_hz'],
                               tuple(create_kwargs['action_names']))
        return store

    def check_compatible(self, resolution: tuple[int, int], rate_hz: float, action_names: tuple[str, ...]) -> None:
        problems = []
        if list(resolution) != self.attrs['resolution']:
            problems.append(f'resolution {list(resolution)} vs stored {self.attrs["resolution"]}')
        if not math.isclose(rate_hz, self.attrs['rate_hz']):
            problems.append(f'rate_hz {rate_hz} vs stored {self.attrs["rate_hz"]}')
        if list(action_names) != self.attrs['action_names']:
            problems.append(f'action_names {list(action_names)} vs stored {self.attrs["action_names"]}')
        if problems:
            raise ClipStoreError(f'cannot append to {self.path}: ' + '; '.join(problems))

    # -- reading -----------------------------------------------------------------------------------------
    def _load_meta(self) -> None:
        if not os.path.lexists(self.path / 'meta' / '.zattrs'):
            raise ClipStoreError(f'{self.path}: meta/.zattrs is missing (it lists the committed episodes); the '
                                 'store is damaged')
        meta_attrs = _read_json(self.path, 'meta/.zattrs', MAX_META_ATTRS_BYTES)
        episodes, stats = meta_attrs.get('episodes', []), meta_attrs.get('stats', {})
        if not isinstance(episodes, list) or not all(isinstance(e, dict) for e in episodes):
            raise ClipStoreError(f'{self.path}: meta/.zattrs "episodes" must be a list of mappings')
        if not isinstance(stats, dict):
            raise ClipStoreError(f'{self.path}: meta/.zattrs "stats" must be a mapping, got {type(stats).__name__}')
        self.episodes: list[dict[str, Any]] = list(episodes)
        self.stats: dict[str, Any] = dict(stats)
        n = len(self.episodes)
        if not os.path.lexists(self.path / 'meta' / 'episode_ends' / '.zarray'):
            raise ClipStoreError(f'{self.path}: meta/episode_ends is missing (not a clip store, or damaged)')
        _check_zarray(self.path, 'meta/episode_ends',
                      _read_json(self.path, 'meta/episode_ends/.zarray', MAX_ATTRS_BYTES), ('int64', ()), None)
        try:
            ends_arr = self.meta['episode_ends']
        except (KeyError, ValueError, TypeError) as exc:
            raise ClipStoreError(f'{self.path}: meta/episode_ends cannot be opened: {exc}') from exc
        if ends_arr.shape[0] < n:
            raise ClipStoreError(f'{self.path}: {n} committed episodes but only {ends_arr.shape[0]} episode_ends')
        ends = np.asarray(CheckedArray(self.path, 'meta/episode_ends', ends_arr, n)[:n], dtype=np.int64)
        if n and (ends[0] <= 0 or np.any(np.diff(ends) <= 0)):
            raise ClipStoreError(f'{self.path}: meta/episode_ends is not strictly increasing: {ends.tolist()}')
        lengths = np.diff(ends, prepend=0)
        for i, (info, length) in enumerate(zip(self.episodes, lengths.tolist())):
            if 'n_frames' in info and info['n_frames'] != length:
                raise ClipStoreError(f'{self.path}: meta/.zattrs says episode {i} has {info["n_frames"]!r} frames, '
                                     f'meta/episode_ends gives it {length}; the store is damaged')
        self.episode_ends = ends
        rows = self.n_frames
        self.data: dict[str, CheckedArray] = {}
        for key in _listed_arrays(self.path):
            where = f'data/{key}/.zarray'
            if not os.path.lexists(self.path / where):
                raise ClipStoreError(f'{self.path}: {where} is missing; the store is damaged')
            meta = _read_json(self.path, where, MAX_ATTRS_BYTES)
            _check_zarray(self.path, f'data/{key}', meta, REQUIRED_KEYS.get(key), self.resolution)
            if meta['shape'][0] < rows:
                raise ClipStoreError(f'{self.path}: data/{key} has {meta["shape"][0]} rows, episodes need {rows}')
            try:
                arr = self._zdata[key]
            except (KeyError, ValueError, TypeError) as exc:
                raise ClipStoreError(f'{self.path}: data/{key} cannot be opened: {exc}') from exc
            self.data[key] = CheckedArray(self.path, f'data/{key}', arr, rows)
        if n:
            missing = sorted(set(REQUIRED_KEYS) - set(self.data))
            if missing:
                raise ClipStoreError(f'{self.path}: {n} committed episode(s) but no array data/{missing[0]} '
                                     f'(missing: {", ".join(missing)}); the store is damaged')

    @property
    def n_episodes(self) -> int:
        return len(self.episodes)

    @property
    def n_frames(self) -> int:
        return int(self.episode_ends[-1]) if self.episode_ends.size else 0

    @property
    def keys(self) -> list[str]:
        return sorted(self.data)

    @property
    def resolution(self) -> tuple[int, int]:
        w, h = self.attrs['resolution']
        return int(w), int(h)


    # -- writing -----------------------------------------------------------------------------------------
    def _require_writable(self) -> None:
        if self.mode != 'a':
            raise ClipStoreError(f'{self.path} is opened read-only')

    @contextlib.contextmanager
    def writing(self) -> Iterator[ClipStore]:
        """Hold the store's write lock (re-entrant); on entry the store is re-read and repaired, so what
        this writer sees includes every episode other writers committed before."""
        self._require_writable()
        if self._lock_depth == 0:
            self._lock.acquire()
            try:
                self._open()
                self.repair()
            except BaseException:
                self._lock.release()
                raise
        self._lock_depth += 1
        try:
            yield self
        finally:
            self._lock_depth -= 1
            if self._lock_depth == 0:
                self._lock.release()

    def discard_if_empty(self) -> bool:
        """Remove this store if it holds no committed episode (a conversion created it, then every input
        failed), so no empty store is left behind for the next command. Under the write lock: a store another
        writer has committed to meanwhile is kept. True when removed."""
        with self.writing():
            if self.n_episodes:
                return False
            trash = self.path.parent / f'.{self.path.name}.discarded-{os.getpid()}-{uuid.uuid4().hex[:8]}'
            os.rename(self.path, trash)
        shutil.rmtree(trash, ignore_errors=True)
        return True

    def repair(self) -> int:
        """Drop rows and episode_ends left behind by an interrupted append; returns rows dropped.

        Call with the write lock held (`writing()` does): rows past the last committed episode may
        otherwise be another writer's append in progress."""
        self._require_writable()
        rows = self.n_frames
        dropped = 0
        if self.n_episodes == 0:
            # Killed during the very first append: whatever arrays exist hold no committed row, and may lack
            # keys the next episode has. Remove them so the rerun starts from an empty store.
            for key in [k for k, _ in self._zdata.arrays()]:
                dropped = max(dropped, self._zdata[key].shape[0])
                del self._zdata[key]
        for _, arr in self._zdata.arrays():
            if arr.shape[0] > rows:
                dropped = max(dropped, arr.shape[0] - rows)
                arr.resize((rows, *arr.shape[1:]))
        ends = self.meta['episode_ends']
        if ends.shape[0] > self.n_episodes:
            ends.resize((self.n_episodes,))
        self._load_meta()
        return dropped

    def _check_episode(self, arrays: dict[str, np.ndarray]) -> int:
        w, h = self.resolution
        lengths = {k: len(v) for k, v in arrays.items()}
        if len(set(lengths.values())) != 1:
            raise ClipStoreError(f'episode arrays have different lengths: {lengths}')
        n = next(iter(lengths.values()))
        if n == 0:
            raise ClipStoreError('refusing to append an empty episode')
        missing = sorted(set(REQUIRED_KEYS) - set(arrays))
        if missing:
            raise ClipStoreError(f'episode lacks required key(s) {missing}')
        existing = set(self.keys)
        if existing and existing != set(arrays):
            raise ClipStoreError(f'episode keys differ from the store: extra {sorted(set(arrays) - existing)}, '
                                 f'missing {sorted(existing - set(arrays))}')
        for key, (_dtype, shape) in REQUIRED_KEYS.items():
            want = tuple(h if i == 0 and s is None else w if s is None else s for i, s in enumerate(shape))
            got = arrays[key].shape[1:]
            if got != want:
                raise ClipStoreError(f'episode {key} has per-frame shape {got}, store expects {want}')
        for key in FINITE_KEYS:
            with np.errstate(over='ignore', invalid='ignore'):
                value = np.asarray(arrays[key]).astype(REQUIRED_KEYS[key][0], copy=False)
            bad = int(np.count_nonzero(~np.isfinite(value)))
            if bad:
                raise ClipStoreError(f'episode {key} has {bad} non-finite value(s) (after conversion to '
                                     f'{REQUIRED_KEYS[key][0]}); refusing to store them')
        return n

    def append_episode(self, arrays: dict[str, np.ndarray], info: dict[str, Any]) -> int:
        """Append one episode atomically (under the write lock); returns its index."""
        with self.writing():
            return self._append(arrays, info)

    def append_new_episode(self, arrays: dict[str, np.ndarray], info: dict[str, Any], key: str = 'uid') -> int | None:
        """Append unless a committed episode has the same `info[key]`; returns its index, or None when skipped.

        The check and the commit happen under one hold of the write lock (which re-reads the store), so two
        writers doing the same work never both commit it. Writers that skip "already done" work use this."""
        with self.writing():
            if any(e.get(key) == info[key] for e in self.episodes):
                return None
            return self._append(arrays, info)

    def _append(self, arrays: dict[str, np.ndarray], info: dict[str, Any]) -> int:
        n = self._check_episode(arrays)
        try:
            return self._write(arrays, info, n)
        except OSError as exc:   # a full disk, a quota, a file-size limit: name the store, not only errno
            raise ClipStoreError(f'{self.path}: cannot write episode {self.n_episodes}: '
                                 f'{exc.strerror or exc}{_free_space(self.path)}; nothing of it was committed '
                                 '(the store keeps its earlier episodes; free space and rerun)') from exc

    def _write(self, arrays: dict[str, np.ndarray], info: dict[str, Any], n: int) -> int:
        chunk_frames = int(self.attrs.get('chunk_frames', 16))
        for key, value in arrays.items():
            value = np.asarray(value)
            if key in self._zdata:
                arr = self._zdata[key]
                if value.shape[1:] != arr.shape[1:]:
                    raise ClipStoreError(f'{key}: per-frame shape {value.shape[1:]} vs stored {arr.shape[1:]}')
                arr.append(value.astype(arr.dtype, copy=False))
            else:
                dtype = REQUIRED_KEYS[key][0] if key in REQUIRED_KEYS else value.dtype
                chunk_t = chunk_frames if _is_image_key(value.shape[1:]) else 4096
                arr = self._zdata.zeros(key, shape=(0, *value.shape[1:]), chunks=(chunk_t, *value.shape[1:]),
                                      dtype=dtype, compressor=_COMPRESSOR)
                arr.append(value.astype(dtype, copy=False))
        ends = self.meta['episode_ends']
        new_end = self.n_frames + n
        ends.resize((self.n_episodes,))   # drop any stale, uncommitted end
        ends.append(np.array([new_end], dtype=np.int64))
        partial = episode_stats(arrays)
        info = {**info, 'index': self.n_episodes, 'n_frames': n, 'stats_partial': partial}
        episodes = [*self.episodes, info]
        stats = aggregate_stats([e['stats_partial'] for e in episodes])
        meta = {'episodes': episodes, 'stats': stats}
        try:
            json.dumps(meta, allow_nan=False)
        except ValueError as exc:
            raise ClipStoreError(f'episode info or statistics hold a non-finite number ({exc}); nothing was '
                                 'committed') from exc
        self.meta.attrs.put(meta)   # the commit point
        self._load_meta()
        return self.n_episodes - 1


def _free_space(path: Path) -> str:
    try:
        return f' ({shutil.disk_usage(path).free:,} bytes free there)'
    except OSError:
        return ''


def _remove_stale_builds(path: Path) -> None:
    """Delete half-built stores next to `path` whose creating process is gone (killed mid-creation)."""
    for tmp in path.parent.glob(f'.{path.name}.creating-*'):
        try:
            pid = int(tmp.name.rsplit('-', 2)[-2])
            os.kill(pid, 0)
        except ProcessLookupError:
            shutil.rmtree(tmp, ignore_errors=True)
        except (ValueError, IndexError, PermissionError):
            continue


def _partial(x: np.ndarray) -> dict[str, Any]:
    x = np.asarray(x, dtype=np.float64)
    x = x.reshape(x.shape[0], -1) if x.ndim > 1 else x.reshape(-1, 1)
    return {'count': int(x.shape[0]), 'sum': x.sum(0).tolist(), 'sumsq': (x * x).sum(0).tolist(),
            'min': x.min(0).tolist(), 'max': x.max(0).tolist()}


def episode_stats(arrays: dict[str, np.ndarray]) -> dict[str, Any]:
    """Sufficient statistics of one episode, aggregated by `aggregate_stats` (cheap to keep per episode)."""
    out = {k: _partial(arrays[k]) for k in LOW_DIM_STATS_KEYS if k in arrays}
    depth = np.asarray(arrays['depth'])
    valid = depth[np.isfinite(depth)].astype(np.float64)
    out['depth'] = {'count': int(valid.size), 'sum': [float(valid.sum())], 'sumsq': [float((valid ** 2).sum())],
                    'min': [float(valid.min())] if valid.size else None,
                    'max': [float(valid.max())] if valid.size else None, 'pixels': int(depth.size)}
    return out


def aggregate_stats(partials: list[dict[str, Any]]) -> dict[str, Any]:
    """Dataset-wide mean/std/min/max per dimension (depth: over valid pixels, with the valid fraction)."""
    stats: dict[str, Any] = {}
    keys = sorted({k for p in partials for k in p})
    for key in keys:
        parts = [p[key] for p in partials if key in p]
        count = sum(p['count'] for p in parts)
        if count == 0:
            continue
        s = np.sum([p['sum'] for p in parts], axis=0)
        ss = np.sum([p['sumsq'] for p in parts], axis=0)
        mean = s / count
        std = np.sqrt(np.maximum(ss / count - mean ** 2, 0.0))
        mins = [p['min'] for p in parts if p['count'] and p['min'] is not None and np.all(np.isfinite(p['min']))]
        maxs = [p['max'] for p in parts if p['count'] and p['max'] is not None and np.all(np.isfinite(p['max']))]
        entry = {'mean': mean.tolist(), 'std': std.tolist(),
                 'min': np.min(mins, axis=0).tolist() if mins else None,
                 'max': np.max(maxs, axis=0).tolist() if maxs else None, 'count': count}
        if key == 'depth':
            entry['valid_fraction'] = count / max(1, sum(p['pixels'] for p in parts))
        stats[key] = entry
    return stats
