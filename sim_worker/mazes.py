"""Maze layouts on a grid of square cells, their validation and their wall segments.

A layout is a list of rows, top row first, written either PointMaze style (lists of ints, 1 = wall,
0 = free, with gymnasium-robotics' "r"/"g"/"c" markers read as free) or as strings, one character
per cell:

    '.' ' ' '0' 'r' 'g' 'c'   free cell
    '#' '1'                   wall, colour assigned automatically
    'R' 'G' 'B' 'Y'           wall of that palette colour (red, green, blue, yellow)

Cells are addressed (row, col) exactly like gymnasium-robotics: row 0 is the top, and the world
frame has its origin at the map centre, x to the right (growing col), y up (shrinking row).

Walls are merged into axis-aligned box *segments* (runs of wall cells of one colour) because
fewer geoms make contacts and ray casts cheaper; each segment has one colour index in PALETTE.
Automatic colours are a greedy colouring of the segments in row-major order that gives touching
segments different colours where the palette allows: deterministic, so a layout always looks the
same.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Sequence

import numpy as np

#: Colour index -> (name, rgba). Index 0 is "no hit" (a ray that reached its range) and never a wall.
PALETTE: tuple[tuple[str, tuple[float, float, float, float]], ...] = (
    ("none", (0.0, 0.0, 0.0, 0.0)),
    ("red", (0.85, 0.20, 0.20, 1.0)),
    ("green", (0.20, 0.65, 0.30, 1.0)),
    ("blue", (0.20, 0.35, 0.85, 1.0)),
    ("yellow", (0.95, 0.80, 0.15, 1.0)),
)
COLOR_NAMES: tuple[str, ...] = tuple(name for name, _ in PALETTE)
NUM_COLORS = len(PALETTE)  # including "none"

_FREE_CHARS = {".", " ", "0", "r", "g", "c"}
_AUTO_WALL_CHARS = {"#", "1"}
_COLOR_CHARS = {"R": 1, "G": 2, "B": 3, "Y": 4}
_AUTO = -1  # wall cell whose colour is chosen by the automatic colouring

# PointMaze layouts, cell for cell as in gymnasium_robotics.envs.maze.maps (U_MAZE, MEDIUM_MAZE,
# LARGE_MAZE), so that results compare with PointMaze on the same cells.
U_MAZE = [
    [1, 1, 1, 1, 1],
    [1, 0, 0, 0, 1],
    [1, 1, 1, 0, 1],
    [1, 0, 0, 0, 1],
    [1, 1, 1, 1, 1],
]
MEDIUM_MAZE = [
    [1, 1, 1, 1, 1, 1, 1, 1],
    [1, 0, 0, 1, 1, 0, 0, 1],
    [1, 0, 0, 1, 0, 0, 0, 1],
    [1, 1, 0, 0, 0, 1, 1, 1],
    [1, 0, 0, 1, 0, 0, 0, 1],
    [1, 0, 1, 0, 0, 1, 0, 1],
    [1, 0, 0, 0, 1, 0, 0, 1],
    [1, 1, 1, 1, 1, 1, 1, 1],
]
LARGE_MAZE = [
    [1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1],
    [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 0, 1],
    [1, 0, 1, 1, 0, 1, 0, 1, 0, 1, 0, 1],
    [1, 0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 1],
    [1, 0, 1, 1, 1, 1, 0, 1, 1, 1, 0, 1],
    [1, 0, 0, 1, 0, 1, 0, 0, 0, 0, 0, 1],
    [1, 1, 0, 1, 0, 1, 0, 1, 0, 1, 1, 1],
    [1, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0, 1],
    [1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1],
]
# A labyrinth whose wall colours are chosen by hand: each corridor is lined with a distinctive
# sequence of colours, so the colour of a ray hit says something about where the robot is.
COLOR_LABYRINTH = [
    "RRRRRRBBBBB",
    "R...R.....B",
    "R.R.R.YYY.B",
    "R.R...Y...G",
    "R.RRGGY.G.G",
    "Y...G...G.G",
    "Y.B.G.BBB.G",
    "Y.B.......G",
    "YYBBBYYYGGG",
]
# An empty room, handy for checks of the robot's motion without walls in the way.
OPEN_ROOM = [
    "#######",
    "#.....#",
    "#.....#",
    "#.....#",
    "#.....#",
    "#.....#",
    "#######",
]

#: Learning benchmark protocol: start ("reset_cell") and goal cells, (row, col) as gymnasium-robotics.
BENCHMARK_CELLS: dict[str, dict[str, tuple[int, int]]] = {
    "umaze": {"reset_cell": (3, 1), "goal_cell": (1, 1)},
    "medium": {"reset_cell": (1, 1), "goal_cell": (6, 6)},
    "large": {"reset_cell": (1, 1), "goal_cell": (7, 10)},
    "labyrinth": {"reset_cell": (1, 1), "goal_cell": (7, 9)},
    "open": {"reset_cell": (5, 1), "goal_cell": (1, 5)},
}

LAYOUTS: dict[str, list] = {
    "umaze": U_MAZE,
    "medium": MEDIUM_MAZE,
    "large": LARGE_MAZE,
    "labyrinth": COLOR_LABYRINTH,
    "open": OPEN_ROOM,
}
_ALIASES = {"u": "umaze", "u_maze": "umaze", "medium_maze": "medium", "large_maze": "large",
            "color_labyrinth": "labyrinth", "colour_labyrinth": "labyrinth", "open_room": "open"}


@dataclass(frozen=True)
class WallSegment:
    """An axis-aligned box of wall cells rows row0..row1, cols col0..col1 (inclusive), one colour."""

    row0: int
    col0: int
    row1: int
    col1: int
    color: int  # index into PALETTE, >= 1


def _parse_cell(value, row: int, col: int) -> int:
    """Cell value -> 0 (free), _AUTO (wall, automatic colour) or a palette index >= 1."""
    if isinstance(value, (bool, np.bool_)):
        raise ValueError(f"maze cell ({row}, {col}) is a bool {value!r}; use 0/1 or characters")
    if isinstance(value, (int, np.integer)):
        if value == 0:
            return 0
        if value == 1:
            return _AUTO
        raise ValueError(f"maze cell ({row}, {col}) = {value!r}: integer cells must be 0 (free) or 1 (wall)")
    if isinstance(value, str) and len(value) == 1:
        if value in _FREE_CHARS:
            return 0
        if value in _AUTO_WALL_CHARS:
            return _AUTO
        if value in _COLOR_CHARS:
            return _COLOR_CHARS[value]
    raise ValueError(
        f"maze cell ({row}, {col}) = {value!r} is not a known cell: free is one of "
        f"{sorted(_FREE_CHARS)} or 0, wall is '#', '1' or 1, coloured wall is one of {sorted(_COLOR_CHARS)}"
    )


class Maze:
    """A validated grid layout: which cells are walls, their colours and their box segments."""

    def __init__(self, layout: Sequence, name: str = "custom", cell_size: float = 1.0):
        if not isinstance(name, str):
            raise ValueError(f"maze name must be a string, got {name!r}")
        cell_size = float(cell_size)
        if not np.isfinite(cell_size) or cell_size <= 0:
            raise ValueError(f"cell_size must be a positive finite number of metres, got {cell_size!r}")
        if isinstance(layout, (str, bytes)) or not isinstance(layout, Sequence) or len(layout) == 0:
            raise ValueError("a maze layout is a non-empty list of rows (strings or lists of cells)")
        rows = []
        for r, row in enumerate(layout):
            if isinstance(row, str):
                cells = list(row)
            elif isinstance(row, (list, tuple, np.ndarray)):
                cells = list(row)
            else:
                raise ValueError(f"maze row {r} is {type(row).__name__}; rows are strings or lists of cells")
            rows.append([_parse_cell(v, r, c) for c, v in enumerate(cells)])
        width = len(rows[0])
        if width == 0:
            raise ValueError("maze rows must not be empty")
        for r, row in enumerate(rows):
            if len(row) != width:
                raise ValueError(f"maze is not rectangular: row {r} has {len(row)} cells, row 0 has {width}")
        codes = np.array(rows, dtype=np.int16)
        border = np.concatenate([codes[0], codes[-1], codes[:, 0], codes[:, -1]])
        if np.any(border == 0):
            raise ValueError("maze must be enclosed: every cell of the outer rows and columns must be a wall")
        if not np.any(codes == 0):
            raise ValueError("maze has no free cell")
        self.name = name
        self.cell_size = cell_size
        self.walls = codes != 0  # bool [rows, cols]
        self.num_rows, self.num_cols = codes.shape
        self.segments: tuple[WallSegment, ...] = self._segments(codes)

    # ---- geometry -------------------------------------------------------------------------------
    @property
    def width_m(self) -> float:
        return self.num_cols * self.cell_size

    @property
    def height_m(self) -> float:
        return self.num_rows * self.cell_size

    def cell_to_xy(self, cell) -> np.ndarray:
        """(row, col) -> world (x, y) of the cell centre, as gymnasium-robotics' cell_rowcol_to_xy."""
        row, col = self.validate_cell(cell, "cell", require_free=False)
        x = (col + 0.5) * self.cell_size - self.width_m / 2
        y = self.height_m / 2 - (row + 0.5) * self.cell_size
        return np.array([x, y], dtype=np.float64)

    def xy_to_cell(self, xy) -> tuple[int, int]:
        """World (x, y) -> (row, col) of the cell that holds it."""
        x, y = float(xy[0]), float(xy[1])
        row = int(np.floor((self.height_m / 2 - y) / self.cell_size))
        col = int(np.floor((x + self.width_m / 2) / self.cell_size))
        return row, col

    def segment_box(self, seg: WallSegment) -> tuple[float, float, float, float]:
        """World (x_min, x_max, y_min, y_max) of a segment."""
        x0 = seg.col0 * self.cell_size - self.width_m / 2
        x1 = (seg.col1 + 1) * self.cell_size - self.width_m / 2
        y1 = self.height_m / 2 - seg.row0 * self.cell_size
        y0 = self.height_m / 2 - (seg.row1 + 1) * self.cell_size
        return x0, x1, y0, y1

    # ---- validation -----------------------------------------------------------------------------
    def validate_cell(self, cell, what: str = "cell", require_free: bool = True) -> tuple[int, int]:
        """Check a (row, col) pair; ValueError naming `what` if malformed, outside or in a wall."""
        try:
            row, col = cell
        except (TypeError, ValueError):
            raise ValueError(f"{what} must be a (row, col) pair, got {cell!r}") from None
        for v in (row, col):
            if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)):
                raise ValueError(f"{what} must be a (row, col) pair of ints, got {cell!r}")
        row, col = int(row), int(col)
        if not (0 <= row < self.num_rows and 0 <= col < self.num_cols):
            raise ValueError(
                f"{what} {(row, col)} is outside maze {self.name!r} ({self.num_rows} rows x {self.num_cols} cols)"
            )
        if require_free and self.walls[row, col]:
            raise ValueError(f"{what} {(row, col)} is inside a wall of maze {self.name!r}")
        return row, col

    def free_cells(self) -> list[tuple[int, int]]:
        return [(int(r), int(c)) for r, c in zip(*np.nonzero(~self.walls))]

    def reachable(self, a, b) -> bool:
        """True if free cell b can be reached from free cell a through 4-connected free cells."""
        a = self.validate_cell(a, "from cell")
        b = self.validate_cell(b, "to cell")
        seen = {a}
        queue = deque([a])
        while queue:
            r, c = queue.popleft()
            if (r, c) == b:
                return True
            for nr, nc in ((r + 1, c), (r - 1, c), (r, c + 1), (r, c - 1)):
                if not self.walls[nr, nc] and (nr, nc) not in seen:
                    seen.add((nr, nc))
                    queue.append((nr, nc))
        return False

    # ---- segments -------------------------------------------------------------------------------
    def _segments(self, codes: np.ndarray) -> tuple[WallSegment, ...]:
        nr, nc = codes.shape
        covered = np.zeros_like(codes, dtype=bool)
        raw: list[list[int]] = []  # [row0, col0, row1, col1, code]
        # Horizontal runs of >= 2 cells of one code first, then vertical runs of what is left.
        for r in range(nr):
            c = 0
            while c < nc:
                code = codes[r, c]
                if code == 0:
                    c += 1
                    continue
                end = c
                while end + 1 < nc and codes[r, end + 1] == code:
                    end += 1
                if end > c:
                    raw.append([r, c, r, end, int(code)])
                    covered[r, c:end + 1] = True
                c = end + 1
        for c in range(nc):
            r = 0
            while r < nr:
                code = codes[r, c]
                if code == 0 or covered[r, c]:
                    r += 1
                    continue
                end = r
                while end + 1 < nr and codes[end + 1, c] == code and not covered[end + 1, c]:
                    end += 1
                raw.append([r, c, end, c, int(code)])
                covered[r:end + 1, c] = True
                r = end + 1
        raw.sort(key=lambda s: (s[0], s[1]))
        # Which segment owns each cell (first one wins), to find touching segments.
        owner = -np.ones_like(codes, dtype=np.int32)
        for k, (r0, c0, r1, c1, _) in enumerate(raw):
            block = owner[r0:r1 + 1, c0:c1 + 1]
            block[block < 0] = k
        colors = [code for *_, code in raw]
        wall_colors = list(range(1, NUM_COLORS))
        for k, (r0, c0, r1, c1, code) in enumerate(raw):
            if code != _AUTO:
                continue
            lo_r, hi_r, lo_c, hi_c = max(r0 - 1, 0), min(r1 + 2, nr), max(c0 - 1, 0), min(c1 + 2, nc)
            neighbours = {int(o) for o in np.unique(owner[lo_r:hi_r, lo_c:hi_c]) if o >= 0 and o != k}
            used = {colors[o] for o in neighbours}
            start = k % len(wall_colors)
            order = wall_colors[start:] + wall_colors[:start]
            colors[k] = next((col for col in order if col not in used), order[0])
        return tuple(WallSegment(r0, c0, r1, c1, colors[k]) for k, (r0, c0, r1, c1, _) in enumerate(raw))

    def __repr__(self) -> str:
        return f"Maze({self.name!r}, {self.num_rows}x{self.num_cols}, {len(self.segments)} wall segments)"


def get_maze(maze="labyrinth", cell_size: float = 1.0) -> Maze:
    """A Maze from a layout name (see LAYOUTS), a layout (list of rows) or a Maze."""
    if isinstance(maze, Maze):
        return maze
    if isinstance(maze, str):
        key = maze.strip().lower()
        key = _ALIASES.get(key, key)
        if key not in LAYOUTS:
            raise ValueError(f"unknown maze {maze!r}: known mazes are {sorted(LAYOUTS)}, or pass a layout (list of rows)")
        return Maze(LAYOUTS[key], name=key, cell_size=cell_size)
    return Maze(maze, name="custom", cell_size=cell_size)


def benchmark_cells(maze_name: str) -> dict[str, tuple[int, int]]:
    """Default start ("reset_cell") and goal ("goal_cell") of a named maze (the learning protocol)."""
    key = _ALIASES.get(maze_name.lower(), maze_name.lower())
    if key not in BENCHMARK_CELLS:
        raise ValueError(f"no benchmark cells for maze {maze_name!r}; known: {sorted(BENCHMARK_CELLS)}")
    return dict(BENCHMARK_CELLS[key])
