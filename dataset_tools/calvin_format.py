"""CALVIN's raw on-disk format: reading it safely, and writing it (for tests,
benchmarks and for exporting play-table rollouts in CALVIN's layout).

A split directory (``task_D_D/training``, ``.../validation``) holds

* ``episode_XXXXXXX.npz``: one frame each (keys ``rgb_static`` (200, 200, 3) uint8, ``rel_actions``
  (7,), ``robot_obs`` (15,), ``scene_obs`` (24,), and others this project ignores);
* ``ep_start_end_ids.npy``: (K, 2) inclusive frame ranges of the contiguous recordings;
* ``scene_info.npy``: pickled dict ``{scene_name: [first_frame, last_frame]}``;
* ``lang_annotations/auto_lang_ann.npy``: pickled dict
  ``{"language": {"ann": [str], "task": [str], "emb": (N, 1, 384)}, "info": {"indx": [(start, end)]}}``
  with inclusive windows.

Pickles are read with the project's restricted unpickler (no imports, no code).
"""

from __future__ import annotations

import hashlib
import re
import struct
import sys
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from limt_lerobot.data import BadInputError
from limt_lerobot.safe_pickle import UnsafePickleError, restricted_load_npy
from limt_lerobot.tasks import scene as S
from limt_lerobot.tasks.registry import ALL_TASKS

ANN_FILE = "lang_annotations/auto_lang_ann.npy"
EP_IDS_FILE = "ep_start_end_ids.npy"
SCENE_INFO_FILE = "scene_info.npy"
FRAME_KEYS = ("rgb_static", "rel_actions", "robot_obs", "scene_obs")
_FRAME_RE = re.compile(r"^episode_(\d{7})\.npz$")

# Block order of scene_obs[6:24] per scene (calvin.md §2.1): the registry uses scene D's red, blue, pink.
BLOCK_ORDER = {
    "A": ("pink", "blue", "red"),
    "B": ("red", "blue", "pink"),
    "C": ("blue", "red", "pink"),
    "D": ("red", "blue", "pink"),
}


def frame_path(split_dir: Path, index: int) -> Path:
    return Path(split_dir) / f"episode_{index:07d}.npz"


def scene_letter(name: str) -> str | None:
    m = re.search(r"([ABCD])$", str(name).strip())
    return m.group(1) if m else None


def block_permutation(scene: str) -> np.ndarray | None:
    """Index array that reorders a scene's scene_obs (24,) to scene D's block order; None if identity."""
    order = BLOCK_ORDER[scene]
    if order == S.BLOCKS:
        return None
    perm = list(range(6))
    for color in S.BLOCKS:
        j = order.index(color)
        perm += list(range(6 + 6 * j, 12 + 6 * j))
    return np.asarray(perm)


@dataclass(frozen=True)
class Window:
    """One annotated window: inclusive frames [start, end], CALVIN's instruction and task name."""

    index: int
    start: int
    end: int
    instruction: str
    task: str

    @property
    def length(self) -> int:
        return self.end - self.start + 1


def split_kind(root: Path) -> str:
    """ "validation" for a CALVIN validation split (its folder name, or the validation-only
    ``lang_annotations/embeddings.npy``), else "training"."""
    root = Path(root)
    if root.name == "validation" or (root / "lang_annotations" / "embeddings.npy").is_file():
        return "validation"
    return "training"


def warn_scene_a(path: Path) -> None:
    """Old task_D_D downloads label their frames calvin_scene_A in scene_info.npy (mees/calvin#40, fixed on the
    server in Feb 2023): converted as A, their blocks would be reordered wrongly. Say so loudly."""
    bar = "!" * 100
    print(
        f"{bar}\nWARNING: {path} says every frame is calvin_scene_A. Old downloads of task_D_D carry exactly this "
        "mislabel (mees/calvin#40):\nif this is environment D's data, rerun with --scene=D (the block order of A is "
        f"pink, blue, red; D's is red, blue, pink).\n{bar}",
        file=sys.stderr,
        flush=True,
    )


class CalvinSplit:
    """A CALVIN split directory, read lazily: only the annotation files are loaded up front."""

    def __init__(self, root: Path, scene: str = "auto"):
        self.root = Path(root)
        if not self.root.is_dir():
            raise BadInputError(f"{self.root}: CALVIN split directory not found")
        self.ann_path = self.root / ANN_FILE
        self.windows = self._read_annotations()
        self.recordings = self._read_ep_ids()
        self.scene_ranges = self._read_scene_info(scene)
        self.split_kind = split_kind(self.root)

    # -------------------------------------------------------------------------------- annotation files
    def _read_annotations(self) -> list[Window]:
        p = self.ann_path
        if not p.is_file():
            raise BadInputError(
                f"{p}: language annotation file missing (CALVIN's lang_annotations/auto_lang_ann.npy); "
                "only annotated windows are converted"
            )
        try:
            ann = restricted_load_npy(p)
        except UnsafePickleError as exc:
            raise BadInputError(f"{p}: refused: {exc}") from None
        except (ValueError, OSError, EOFError) as exc:
            raise BadInputError(f"{p}: cannot read the annotation file ({exc})") from None
        try:
            texts = list(ann["language"]["ann"])
            tasks = list(ann["language"]["task"])
            indx = list(ann["info"]["indx"])
        except (KeyError, TypeError) as exc:
            raise BadInputError(
                f"{p}: not CALVIN's annotation structure "
                f"({{'language': {{'ann', 'task'}}, 'info': {{'indx'}}}}); missing {exc}"
            ) from None
        if not (len(texts) == len(tasks) == len(indx)):
            raise BadInputError(
                f"{p}: {len(texts)} instructions, {len(tasks)} task names and {len(indx)} windows; "
                "they must be equally many"
            )
        out = []
        for i, (text, task, win) in enumerate(zip(texts, tasks, indx)):
            if not isinstance(text, str) or not isinstance(task, str):
                raise BadInputError(
                    f"{p}: window {i}: instruction and task must be strings, got {text!r}, {task!r}"
                )
            if task not in ALL_TASKS:
                raise BadInputError(
                    f"{p}: window {i}: unknown task name {task!r}; known: {', '.join(ALL_TASKS)}"
                )
            try:
                start, end = (int(win[0]), int(win[1]))
            except (TypeError, ValueError, IndexError):
                raise BadInputError(f"{p}: window {i}: expected (start, end), got {win!r}") from None
            if start < 0 or end < start:
                raise BadInputError(f"{p}: window {i}: invalid frame range ({start}, {end})")
            out.append(Window(i, start, end, text.strip(), task))
        return out

    def _read_ep_ids(self) -> np.ndarray | None:
        p = self.root / EP_IDS_FILE
        if not p.is_file():
            return None
        try:
            ids = np.asarray(restricted_load_npy(p)).astype(np.int64)
        except (UnsafePickleError, ValueError, OSError) as exc:
            raise BadInputError(f"{p}: cannot read ({exc})") from None
        if ids.ndim != 2 or ids.shape[1] != 2:
            raise BadInputError(f"{p}: expected (K, 2) inclusive frame ranges, got shape {ids.shape}")
        return ids

    def _read_scene_info(self, scene: str) -> list[tuple[str, int, int]]:
        """[(scene letter, first, last)]; ``scene`` other than "auto" forces one scene for all frames."""
        if scene != "auto":
            if scene not in BLOCK_ORDER:
                raise BadInputError(f"--scene must be auto, A, B, C or D, got {scene!r}")
            return [(scene, 0, 2**62)]
        p = self.root / SCENE_INFO_FILE
        if not p.is_file():
            return [("D", 0, 2**62)]  # validation splits and exports of this project: scene D
        try:
            info = restricted_load_npy(p)
        except UnsafePickleError as exc:
            raise BadInputError(f"{p}: refused: {exc}") from None
        except (ValueError, OSError, EOFError) as exc:
            raise BadInputError(f"{p}: cannot read ({exc})") from None
        if not isinstance(info, dict):
            raise BadInputError(
                f"{p}: expected a dict {{scene_name: [first, last]}}, got {type(info).__name__}"
            )
        out = []
        for name, rng in info.items():
            letter = scene_letter(name)
            if letter is None:
                raise BadInputError(
                    f"{p}: unknown scene {name!r} (expected calvin_scene_A..D); pass --scene=A|B|C|D"
                )
            out.append((letter, int(rng[0]), int(rng[1])))
        if {letter for letter, _, _ in out} == {"A"}:
            warn_scene_a(p)
        return out

    def scene_of(self, frame: int) -> str:
        for letter, lo, hi in self.scene_ranges:
            if lo <= frame <= hi:
                return letter
        raise BadInputError(f"{self.root / SCENE_INFO_FILE}: frame {frame} lies in no scene's range")

    def fingerprint(self) -> dict:
        h = hashlib.sha256(self.ann_path.read_bytes()).hexdigest()
        return {"src": str(self.root.absolute()), "annotations_sha256": h, "windows": len(self.windows)}

    def check_windows(self) -> int:
        """Fail fast, before any work, if a window needs a frame file that is not there or spans two
        recordings. CALVIN's annotator stores ``(start, start + length)``, which read as inclusive can
        reach one frame past the end of its recording; such a window is shortened by that frame.
        Returns how many windows were shortened."""
        clipped = 0
        out = []
        for w in self.windows:
            if self.recordings is not None:
                inside = (self.recordings[:, 0] <= w.start) & (w.end <= self.recordings[:, 1])
                if not inside.any():
                    rec = (self.recordings[:, 0] <= w.start) & (w.start <= self.recordings[:, 1])
                    if rec.any() and w.end == int(self.recordings[rec][0, 1]) + 1 and w.end > w.start:
                        w = Window(w.index, w.start, w.end - 1, w.instruction, w.task)
                        clipped += 1
                    else:
                        raise BadInputError(
                            f"{self.root / EP_IDS_FILE}: window {w.index} (frames {w.start}..{w.end}) "
                            "crosses a recording boundary"
                        )
            for f in (w.start, w.end):
                if not frame_path(self.root, f).is_file():
                    raise BadInputError(
                        f"{frame_path(self.root, f)}: frame file missing "
                        f"(needed by window {w.index}, frames {w.start}..{w.end}, {w.task!r})"
                    )
            out.append(w)
        self.windows = out
        self.clipped = clipped
        return clipped

    # -------------------------------------------------------------------------------- frames
    def read_frame(
        self, index: int, window: Window | None = None, image_hw: tuple[int, int] | None = None
    ) -> dict:
        return read_frame(self.root, index, window, image_hw)


def read_frame(
    split_dir: Path, index: int, window: Window | None = None, image_hw: tuple[int, int] | None = None
) -> dict:
    """The four arrays this project uses from frame ``index`` of a split, validated; errors name the file
    (and the window)."""
    p = frame_path(split_dir, index)
    where = f"{p}" + (f" (window {window.index}, frame {index})" if window else "")
    out = read_npz_fast(p, FRAME_KEYS)
    if out is None:  # anything unusual (or broken): numpy's reader decides, and its error is reported
        if not p.is_file():
            raise BadInputError(f"{where}: frame file missing")
        try:
            with np.load(p, allow_pickle=False) as z:
                missing = [k for k in FRAME_KEYS if k not in z.files]
                if missing:
                    raise BadInputError(f"{where}: keys {missing} missing (has {sorted(z.files)})")
                out = {k: z[k] for k in FRAME_KEYS}
        except BadInputError:
            raise
        except (zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError, zlib.error) as exc:
            raise BadInputError(
                f"{where}: cannot read (truncated or corrupt npz: {type(exc).__name__}: {exc})"
            ) from None
    rgb = out["rgb_static"]
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise BadInputError(f"{where}: rgb_static is {rgb.dtype}{rgb.shape}, expected uint8 (H, W, 3)")
    if image_hw is not None and tuple(rgb.shape[:2]) != tuple(image_hw):
        raise BadInputError(f"{where}: rgb_static is {rgb.shape[:2]}, other frames are {tuple(image_hw)}")
    for key, n in (("rel_actions", 7), ("robot_obs", S.ROBOT_OBS_DIM), ("scene_obs", S.SCENE_OBS_DIM)):
        a = out[key]
        if a.shape != (n,) or not np.issubdtype(a.dtype, np.number):
            raise BadInputError(f"{where}: {key} is {a.dtype}{a.shape}, expected ({n},) numbers")
        if not np.all(np.isfinite(a)):
            raise BadInputError(f"{where}: {key} holds non-finite values")
    return out


_NPY_HEADER = re.compile(
    r"\{'descr': '([<>|=]?[a-z]\d+)', 'fortran_order': (False|True), 'shape': \(([\d, ]*)\), *\}"
)


def read_npz_fast(path: Path, keys: tuple[str, ...]) -> dict[str, np.ndarray] | None:
    """``{key: array}`` of the ``keys`` of an ``np.savez[_compressed]`` file, read straight from its zip
    structure (about half the CPU of ``np.load``, which the per-frame cost of a conversion is mostly).

    Handles what numpy writes (stored or deflated members, npy format 1-3 headers of plain dtypes, CRC
    checked); returns None for anything else or anything broken, so the caller falls back to ``np.load``.
    """
    try:
        with open(path, "rb") as fh:
            data = fh.read()
        eocd = data.rfind(b"PK\x05\x06", max(0, len(data) - 65557))
        if eocd < 0:
            return None
        n_entries, _, cd_offset = struct.unpack_from("<HII", data, eocd + 10)
        want = {f"{k}.npy": k for k in keys}
        out: dict[str, np.ndarray] = {}
        pos = cd_offset
        for _ in range(n_entries):
            sig, method, crc, csize, usize, nlen, elen, clen, local = struct.unpack_from(
                "<I6xH4xIIIHHH8xI", data, pos
            )
            if sig != 0x02014B50 or 0xFFFFFFFF in (csize, usize, local):  # not a central record, or zip64
                return None
            name = data[pos + 46 : pos + 46 + nlen].decode("utf-8", "replace")
            pos += 46 + nlen + elen + clen
            key = want.get(name)
            if key is None:
                continue
            lsig, lnlen, lelen = struct.unpack_from("<I22xHH", data, local)
            if lsig != 0x04034B50:
                return None
            start = local + 30 + lnlen + lelen
            raw = data[start : start + csize]
            if method == 8:
                buf = zlib.decompress(raw, -15, usize)
            elif method == 0:
                buf = raw
            else:
                return None
            if len(buf) != usize or zlib.crc32(buf) != crc or buf[:6] != b"\x93NUMPY":
                return None
            if buf[6] == 1:
                (hlen,), h0 = struct.unpack_from("<H", buf, 8), 10
            elif buf[6] in (2, 3):
                (hlen,), h0 = struct.unpack_from("<I", buf, 8), 12
            else:
                return None
            m = _NPY_HEADER.fullmatch(buf[h0 : h0 + hlen].decode("latin1").rstrip())
            if m is None:
                return None
            dtype = np.dtype(m.group(1))
            if dtype.hasobject:
                return None
            shape = tuple(int(x) for x in m.group(3).split(",") if x.strip())
            count = int(np.prod(shape, dtype=np.int64))
            if len(buf) - (h0 + hlen) != count * dtype.itemsize:
                return None
            arr = np.frombuffer(buf, dtype, count=count, offset=h0 + hlen)
            out[key] = arr.reshape(shape, order="F" if m.group(2) == "True" else "C")
        return out if len(out) == len(keys) else None
    except (OSError, struct.error, zlib.error, ValueError, TypeError):
        return None


# ------------------------------------------------------------------------------------------------ writing
def write_frame(
    split_dir: Path,
    index: int,
    rgb_static: np.ndarray,
    rel_actions: np.ndarray,
    robot_obs: np.ndarray,
    scene_obs: np.ndarray,
    extra: dict | None = None,
    compressed: bool = True,
) -> Path:
    """Write one ``episode_XXXXXXX.npz`` the way CALVIN does (its keys; ``extra`` adds others)."""
    p = frame_path(split_dir, index)
    arrays = {
        "rgb_static": np.asarray(rgb_static, np.uint8),
        "rel_actions": np.asarray(rel_actions, np.float64),
        "robot_obs": np.asarray(robot_obs, np.float64),
        "scene_obs": np.asarray(scene_obs, np.float64),
        **(extra or {}),
    }
    (np.savez_compressed if compressed else np.savez)(p, **arrays)
    return p


def write_split_meta(
    split_dir: Path,
    recordings: list[tuple[int, int]],
    windows: list[tuple[int, int, str, str]],
    scene_info: dict | None = None,
    emb_dim: int = 384,
) -> None:
    """Write ``ep_start_end_ids.npy``, ``scene_info.npy`` and ``lang_annotations/auto_lang_ann.npy``.

    ``windows``: (start, end inclusive, instruction, task name).
    """
    split_dir = Path(split_dir)
    np.save(split_dir / EP_IDS_FILE, np.asarray(recordings, np.int64).reshape(-1, 2))
    if scene_info is None:
        last = max((e for _, e in recordings), default=0)
        scene_info = {"calvin_scene_D": [0, int(last)]}
    np.save(split_dir / SCENE_INFO_FILE, np.array(scene_info, dtype=object), allow_pickle=True)
    ann = {
        "language": {
            "ann": [w[2] for w in windows],
            "task": [w[3] for w in windows],
            "emb": np.zeros((len(windows), 1, emb_dim), np.float32),
        },
        "info": {"episodes": [], "indx": [(int(w[0]), int(w[1])) for w in windows]},
    }
    (split_dir / "lang_annotations").mkdir(parents=True, exist_ok=True)
    np.save(split_dir / ANN_FILE, np.array(ann, dtype=object), allow_pickle=True)
