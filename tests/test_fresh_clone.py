"""A clone of the repository is all a user has: nothing in it may point outside it.

``test01`` reads every text file of the checkout (this file aside: it spells the patterns)
and fails on a path that leaves the repository: an absolute path of a development machine
(``/work/...``, ``/home/...``), the data folder beside the repository (``shared/data``), a
relative path that climbs above the root (``../`` in scenes, the README, the Makefile, links
and string literals), and a Python path built from ``__file__`` that climbs above it
(``Path(__file__).parents[2]`` in ``tests/``, ``ROOT.parent``). ``test02`` copies the
checkout's files into a folder of their own, with nothing beside it, and loads every scene of
``scenes/`` there.
"""

import ast
import os
import re
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: Folders that are not part of a clone (build outputs, environments, caches, images).
SKIPPED = {".git", ".venv", "build", "dist", "__pycache__", ".pytest_cache", "_output",
           "renders", "references"}
#: Absolute paths of development machines (not system paths such as /usr/lib, /dev/null).
MACHINE_PATH = re.compile(r"(?<![\w.~-])/(?:work|home|Users|mnt|data|opt|root|srv|scratch)/")
#: The data folder beside the repository that the teapot once came from.
SHARED_DATA = re.compile(r"shared/data|\.\./shared\b")
#: A relative path with parent steps (``../x``, ``../../x``).
CLIMB = re.compile(r"(?<![\w./-])((?:\.\./)+)[\w$.-]")


def repository_files():
    """Every text file of the checkout, relative to the root."""
    files = []
    for folder, subfolders, names in os.walk(ROOT):
        subfolders[:] = sorted(d for d in subfolders if d not in SKIPPED
                               and not d.endswith(".egg-info"))
        for name in sorted(set(names) - SKIPPED):  # .git is a file in a git worktree
            path = Path(folder, name)
            try:
                text = path.read_text(encoding="utf-8")
            except (UnicodeDecodeError, OSError):
                continue  # binary (images, EXR references)
            if path != Path(__file__).resolve():
                files.append((path.relative_to(ROOT), text))
    return files


def leaves(relative, base):
    """Whether ``relative`` (a path with ``..`` steps), read from the folder ``base`` (a path
    relative to the root), leaves the root."""
    depth = len(base.parts)
    for part in Path(relative).parts:
        depth += -1 if part == ".." else 0 if part == "." else 1
        if depth < 0:
            return True
    return False


def climbing_strings(relative, text):
    """``(line, what)`` of the ``../`` paths in a text file that leave the root, read from the
    file's folder (scenes, links; the README's and the Makefile's commands run at the root,
    their folder). In Python files only string literals count, read from the root (the
    working directory of the tests and tools), docstrings aside (they may describe paths of
    other trees)."""
    if relative.suffix == ".py":
        base, lines = Path("."), list(_string_literals(text))
    else:
        base, lines = relative.parent, enumerate(text.splitlines(), 1)
    for number, line in lines:
        for match in CLIMB.finditer(line):
            path = line[match.start(1):].split()[0].strip("\"'`),>]")
            if leaves(path, base):
                yield number, path


def _string_literals(text):
    """``(line, value)`` of a Python file's string constants, docstrings excepted."""
    tree = ast.parse(text)
    docstrings = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) \
                and node.body and isinstance(node.body[0], ast.Expr) \
                and isinstance(node.body[0].value, ast.Constant):
            docstrings.add(id(node.body[0].value))
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) \
                and id(node) not in docstrings:
            yield node.lineno, node.value


def python_anchors(relative, text):
    """``(line, what)`` of paths built from ``__file__`` (or from a module-level name bound to
    one) that climb above the root: ``.parent``, ``.parents[k]``, ``os.path.dirname``,
    ``".."`` joined in."""
    tree = ast.parse(text)
    depth = {"__file__": len(relative.parts)}  # a file counts as one step below its folder

    def level(node):
        """Folders below the root of a path expression, or None if it is not one."""
        if isinstance(node, ast.Name):
            return depth.get(node.id)
        if isinstance(node, ast.Call):
            func = node.func
            name = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", "")
            if name in ("Path", "PurePath", "abspath", "realpath", "normpath", "fspath") \
                    and node.args:
                return level(node.args[0])
            if name in ("resolve", "absolute") and isinstance(func, ast.Attribute):
                return level(func.value)
            if name == "dirname" and node.args:
                inner = level(node.args[0])
                return None if inner is None else inner - 1
            if name == "join" and node.args:
                return joined(level(node.args[0]), node.args[1:])
            return None
        if isinstance(node, ast.Attribute) and node.attr == "parent":
            inner = level(node.value)
            return None if inner is None else inner - 1
        if isinstance(node, ast.Subscript) and isinstance(node.value, ast.Attribute) \
                and node.value.attr == "parents" and isinstance(node.slice, ast.Constant):
            inner = level(node.value.value)
            return None if inner is None else inner - 1 - node.slice.value
        if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Div):
            return joined(level(node.left), [node.right])
        return None

    def joined(inner, parts):
        """The level after joining ``parts`` (string constants step by their components,
        other expressions one folder down); the lowest level passed, if below the root."""
        if inner is None:
            return None
        for part in parts:
            steps = Path(part.value).parts if isinstance(part, ast.Constant) \
                and isinstance(part.value, str) else ["?"]
            for step in steps:
                inner += -1 if step == ".." else 1
                if inner < 0:
                    return inner
        return inner

    for node in tree.body:  # module-level names bound to paths: ROOT, REPO, HERE, ...
        if isinstance(node, ast.Assign) and len(node.targets) == 1 \
                and isinstance(node.targets[0], ast.Name):
            value = level(node.value)
            if value is not None:
                depth[node.targets[0].id] = value
    for node in ast.walk(tree):
        value = level(node)
        if value is not None and value < 0:
            yield node.lineno, ast.get_source_segment(text, node)


def test01_nothing_points_outside_the_repository():
    files = repository_files()
    assert any(path == Path("README.md") for path, _ in files)
    assert any(path.parts[0] == "tests" for path, _ in files)
    offences = []
    for relative, text in files:
        for number, line in enumerate(text.splitlines(), 1):
            for pattern in (MACHINE_PATH, SHARED_DATA):
                if pattern.search(line):
                    offences.append(f"{relative}:{number}: {line.strip()}")
        offences += [f"{relative}:{n}: {what}" for n, what in climbing_strings(relative, text)]
        if relative.suffix == ".py":
            offences += [f"{relative}:{n}: {what}" for n, what in python_anchors(relative, text)]
    assert not offences, "paths that leave the repository:\n" + "\n".join(offences)


def test01b_the_scan_finds_what_it_looks_for(tmp_path):
    """The scan above can fail: each kind of path it looks for is found in a sample."""
    examples = {
        Path("tests/x.py"): 'from pathlib import Path\nA = Path(__file__).resolve().parents[2]\n',
        Path("tools/y.py"): 'from pathlib import Path\nROOT = Path(__file__).parents[1]\n'
                            'B = ROOT.parent / "data"\n',
        Path("examples/z.py"): 'import os\nC = os.path.join(os.path.dirname(__file__), "..", '
                               '"..", "x")\n',
    }
    for relative, text in examples.items():
        assert list(python_anchors(relative, text)), relative
    assert not list(python_anchors(Path("tests/ok.py"),
                                   "from pathlib import Path\nR = Path(__file__).parents[1]\n"
                                   "S = (R / 'mi_bezier').parent\n"))
    assert list(climbing_strings(Path("scenes/a.xml"), '<default value="../../x.bpt"/>'))
    assert not list(climbing_strings(Path("scenes/a.xml"), '<default value="../mi_bezier/x"/>'))
    assert list(climbing_strings(Path("README.md"), '"filename": "../x.bpt"'))
    assert MACHINE_PATH.search('TEAPOT = "/work/x/teapot.bpt"')
    assert not MACHINE_PATH.search('os.open("/dev/null")')


LOAD_SCENES = textwrap.dedent("""
    import sys
    from pathlib import Path
    import mi_bezier
    import mitsuba as mi
    mi.set_variant("llvm_ad_rgb")
    assert Path(mi_bezier.__file__).resolve().is_relative_to(Path.cwd().resolve())
    for scene in sorted(Path("scenes").glob("*.xml")):
        loaded = mi.load_file(str(scene), res_x=16, res_y=12, spp=1)
        count = sum(type(s).__name__ == "BezierShape" for s in loaded.shapes())
        print(scene.name, count)
""")


def checkout_files():
    """The files a clone has: git's list of tracked and not ignored files when the checkout is
    a git work tree, else every file outside :data:`SKIPPED`."""
    try:
        listed = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard"],
                                cwd=ROOT, capture_output=True, text=True, check=True).stdout
        return [Path(line) for line in listed.splitlines()
                if line and (ROOT / line).is_file()]
    except (OSError, subprocess.CalledProcessError):
        return [p.relative_to(ROOT) for p in ROOT.rglob("*")
                if p.is_file() and not SKIPPED & set(p.relative_to(ROOT).parts)]


def test02_scenes_load_from_a_copy_with_nothing_beside_it(tmp_path):
    """Every scene of ``scenes/`` loads from a copy of the checkout in a folder of its own
    (so ``../..`` of it holds no data), with the copy's package."""
    clone = tmp_path / "alone" / "mi_bezier_clone"
    for relative in checkout_files():
        if relative.parts[0] in ("scenes", "mi_bezier"):
            (clone / relative).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / relative, clone / relative)
    assert (clone / "mi_bezier" / "data" / "teapot.bpt").is_file()
    env = {**os.environ, "PYTHONPATH": str(clone)}
    result = subprocess.run([sys.executable, "-c", LOAD_SCENES], cwd=clone, env=env,
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    counts = dict(line.split() for line in result.stdout.splitlines())
    assert set(counts) == {p.name for p in (ROOT / "scenes").glob("*.xml")}
    assert all(int(n) >= 1 for n in counts.values()), counts
