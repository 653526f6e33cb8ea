"""Every code block of README.md runs as written, from the checkout's root, so that the README
cannot drift from the code.

The rules, by a block's language and the HTML comment on the line before it:

- ``python``: run as a script in a fresh interpreter whose working directory is the root; a
  line ``print(...)  # TEXT`` must print ``TEXT`` (``...`` in it stands for anything).
- ``xml`` after ``<!-- fragment -->``: the shapes of a scene saved in ``scenes/`` (its file
  names are relative to that folder); wrapped in a scene with a sensor, an integrator and a
  light, loaded and rendered small. Other ``xml`` blocks are whole scenes, rendered small.
- ``sh`` after ``<!-- synopsis -->``: usage lines ``mi-bezier COMMAND ...``; every ``--option``
  they name must be an option of that command.
- other ``sh`` blocks, line by line: ``make TARGET`` must name a target of the Makefile (not
  run: it creates a virtual environment and takes minutes); ``pip install`` is not run (it
  downloads) but an extra ``.[name]`` must exist in pyproject.toml; ``mi-bezier render`` runs
  with ``--res 32x24 --spp 1`` appended and its output in a temporary folder (the scene, the
  integrator and the options are checked, not the picture); other ``mi-bezier`` commands run
  as written. Any other command fails the test: it needs a rule here.
"""

import os
import re
import shlex
import subprocess
import sys
import textwrap
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
#: What `mi-bezier render` lines get appended: a quick render of the same scene.
QUICK_RENDER = ["--res", "32x24", "--spp", "1", "--pass-spp", "1"]


def code_blocks():
    """``(language, marker, code, line)`` of every fenced block: ``marker`` is the text of
    an HTML comment on the line before the fence (or ``""``), ``line`` the fence's line."""
    lines = README.read_text(encoding="utf-8").splitlines()
    blocks, k = [], 0
    while k < len(lines):
        fence = re.fullmatch(r"```(\w*)\s*", lines[k])
        if fence:
            end = next(m for m in range(k + 1, len(lines)) if lines[m].startswith("```"))
            comment = re.fullmatch(r"<!--\s*(.*?)\s*-->", lines[k - 1].strip()) if k else None
            blocks.append((fence.group(1), comment.group(1) if comment else "",
                           "\n".join(lines[k + 1:end]) + "\n", k + 1))
            k = end
        k += 1
    return blocks


BLOCKS = code_blocks()


def run(args, timeout=300, **kwargs):
    result = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=timeout,
                            **kwargs)
    assert result.returncode == 0, (f"{args} failed ({result.returncode}):\n"
                                    f"{result.stdout[-3000:]}\n{result.stderr[-3000:]}")
    return result


def mi_bezier(*args, **kwargs):
    return run([sys.executable, "-m", "mi_bezier", *args], **kwargs)


def blocks_of(language):
    found = [(marker, code, line) for lang, marker, code, line in BLOCKS if lang == language]
    return pytest.mark.parametrize("marker, code, line", found,
                                   ids=[f"line{line}" for _, _, line in found])


def test01_blocks_found():
    """The README has the blocks these tests know how to run, and no other kind."""
    languages = {language for language, _, _, _ in BLOCKS}
    assert {"python", "xml", "sh"} <= languages
    assert languages <= {"python", "xml", "sh"}, f"no rule for {languages}"
    assert {marker for _, marker, _, _ in BLOCKS} <= {"", "fragment", "synopsis"}


@blocks_of("python")
def test02_python(marker, code, line):
    result = run([sys.executable, "-c", code])
    for expected in re.findall(r"^[ \t]*print\(.*\)[ \t]*#[ \t]*(.+?)[ \t]*$", code, re.M):
        pattern = ".*".join(re.escape(part) for part in expected.split("..."))
        assert re.search(rf"^{pattern}$", result.stdout, re.M), \
            f"README line {line}: expected a line {expected!r}, got:\n{result.stdout}"


SCENE_PARTS = """
    <sensor type="perspective">
        <float name="fov" value="45"/>
        <transform name="to_world">
            <lookat origin="4, -4, 3" target="0, 0, 0.8" up="0, 0, 1"/>
        </transform>
        <sampler type="independent"><integer name="sample_count" value="4"/></sampler>
        <film type="hdrfilm"><integer name="width" value="32"/><integer name="height" value="24"/>
        </film>
    </sensor>
    <integrator type="path"/>
    <emitter type="constant"/>
"""

RENDER_SCENE = textwrap.dedent("""
    import sys
    import numpy as np
    import mi_bezier
    import mitsuba as mi
    mi.set_variant("llvm_ad_rgb")
    mi.file_resolver().prepend(sys.argv[2])   # as for a scene saved in that folder
    scene = mi.load_file(sys.argv[1])
    image = np.array(mi.render(scene))
    assert np.isfinite(image).all() and image.max() > 0, image
    print(sum(type(s).__name__ == "BezierShape" for s in scene.shapes()))
""")


@blocks_of("xml")
def test03_xml(marker, code, line, tmp_path):
    root = ET.fromstring(code)
    assert root.tag == "scene"
    shapes = len(root.findall("shape"))
    if marker == "fragment":
        assert root.find("sensor") is None, f"README line {line}: a fragment has no sensor"
        for element in ET.fromstring(f"<parts>{SCENE_PARTS}</parts>"):
            root.append(element)
    else:
        assert root.find("sensor") is not None and root.find("integrator") is not None, \
            f"README line {line}: a scene without sensor or integrator is marked a fragment"
    scene = tmp_path / "scene.xml"
    scene.write_text(ET.tostring(root, encoding="unicode"))
    result = run([sys.executable, "-c", RENDER_SCENE, str(scene), str(ROOT / "scenes")])
    assert int(result.stdout.split()[-1]) == shapes


def command_lines(code):
    """The commands of a shell block: comments and blank lines dropped."""
    lines = (line.split(" #", 1)[0].strip() for line in code.splitlines())
    return [line for line in lines if line and not line.startswith("#")]


def makefile_targets():
    return set(re.findall(r"^([\w.-]+)\s*:", (ROOT / "Makefile").read_text(), re.M))


@blocks_of("sh")
def test04_sh(marker, code, line, tmp_path):
    for command in command_lines(code):
        if marker == "synopsis":
            words = command.split()
            assert words[0] == "mi-bezier", command
            accepted = mi_bezier(words[1], "--help", timeout=120).stdout
            for option in re.findall(r"--[\w-]+", command):
                assert re.search(rf"(^|[\s,\[]){re.escape(option)}\b", accepted), \
                    f"README line {line}: `mi-bezier {words[1]}` has no option {option}"
            continue
        words = shlex.split(command)
        if words[0] == "make":
            missing = set(words[1:]) - makefile_targets()
            assert not missing, f"README line {line}: no Makefile target {missing}"
        elif words[:2] == ["pip", "install"]:
            tomllib = pytest.importorskip("tomllib")  # Python >= 3.11
            extras = tomllib.loads((ROOT / "pyproject.toml").read_text())[
                "project"]["optional-dependencies"]
            for word in words[2:]:
                match = re.fullmatch(r"\.\[([\w,-]+)\]", word)
                assert match, f"README line {line}: install from the clone ('.[extra]')"
                assert set(match.group(1).split(",")) <= set(extras), command
        elif words[0] == "mi-bezier":
            args = words[1:]
            if "-o" in args:  # outputs go to a temporary folder
                at = args.index("-o") + 1
                args[at] = str(tmp_path / Path(args[at]).name)
            if args[0] == "render":
                args += QUICK_RENDER
            mi_bezier(*args)
            if "-o" in args:
                assert Path(args[args.index("-o") + 1]).is_file()
        else:
            pytest.fail(f"README line {line}: no rule to run {command!r}")


def test05_environment_is_the_checkout():
    """A python block imports the checkout's package (its working directory comes first on
    the path), which is the one these tests check."""
    result = run([sys.executable, "-c", "import mi_bezier; print(mi_bezier.__file__)"],
                 env={**os.environ, "PYTHONPATH": ""})
    assert Path(result.stdout.strip()).resolve().is_relative_to(ROOT)
