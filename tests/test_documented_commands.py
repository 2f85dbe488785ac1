"""Every shell command of README.md and docs/*.md, run as a user would run it.

Each ```bash block of a document is a shell command list: continuation lines are joined, comments and blank
lines dropped, ``A && B`` is two commands. A document's commands run in order, in a fresh working directory of
their own (generate, then train, then evaluate ...), ``dynflowdrive ...`` in-process through
``dynflowdrive.cli.main``, which must return 0. What cannot run here is named in ``ALLOWED`` with the reason,
and every entry must still be in its document. The commands are shrunk to seconds by the words of ``SHRINK``,
which set sizes and budgets only (the same code runs): a documented command that fails is a failing test.

Blocks fenced ```text, ```yaml or ```python are output, files and code, not commands; no ```sh, ```shell,
```console or unlabelled block may hold a command, so none escapes.
"""

from __future__ import annotations

import importlib.util
import re
import shlex
import subprocess
from dataclasses import dataclass
from pathlib import Path

import pytest

from dynflowdrive.cli import build_parser, main
from dynflowdrive.compose import compose

pytestmark = [pytest.mark.usefixtures("one_thread"),
              pytest.mark.filterwarnings("ignore:.*does not have many workers:UserWarning"),
              pytest.mark.filterwarnings("ignore:.*smaller than the logging interval:UserWarning")]

ROOT = Path(__file__).parents[1]
DOCUMENTS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
FENCE = re.compile(r"^[ \t]*```([\w-]*)[ \t]*\n(.*?)^[ \t]*```[ \t]*$", re.MULTILINE | re.DOTALL)
SHELL_LIKE = ("", "sh", "shell", "console", "zsh")  # fences that must not hide a command
COMMAND_LINE = re.compile(r"^\s*(\$\s*)?(dynflowdrive|torchrun|srun|python -m dynflowdrive)\s")

# The words that shrink a command to seconds: (subcommand, a pattern its text must hold or None, the words).
# Every matching row applies, in this order. `key=value` words go right after the command's own (so they win),
# options at the end. They set sizes and budgets only: the command runs the code it runs as documented.
WORLD = ("world.train_scenes=1", "world.val_scenes=1", "world.test_scenes=1", "world.scene_seconds=4.0")
VAE = ("vae.block_out_channels=[8,16]", "vae.norm_num_groups=8")  # the pretraining and its readers alike
PLANNER = ("model.width=32", "model.scene_queries=4", "model.heads=2", "model.feedforward=64",
           "model.encoder_layers=1", "model.decoder_layers=1")
WORLD_MODEL = ("world_model.width=32", "world_model.heads=2", "world_model.feedforward=64", "world_model.layers=1")
BUDGET = ("train.max_steps=2", "train.batch_size=4", "data.workers=0")
SHRINK: list[tuple[str, str | None, tuple[str, ...]]] = [
    ("generate", None, WORLD),
    ("generate", "navsim", ("world.scene_seconds=8.0",)),  # 8 waypoints over 4 s need a longer scene
    ("pretrain-vae", None, (*VAE, "vae.steps=2")),
    ("anchors", "--modes 256", ("--modes", "8")),  # a tiny world holds fewer than 256 trajectories
    ("train", None, (*BUDGET, *PLANNER, *WORLD_MODEL, *VAE)),
    ("train", "navsim", ("model.num_modes=8",)),  # the 8 anchors above
    ("main", None, (*WORLD, *BUDGET, *PLANNER, *WORLD_MODEL, "vae.steps=2")),
    ("visualize", None, ("--samples", "2")),
    ("train", "world_model=linear", ("--config-dir", "groups")),  # docs/extending.md step 3 (SETUP writes it)
    ("prepare-nuscenes", None, ("nuscenes.image_height=0", "nuscenes.image_width=0")),  # the export's 64 x 112
    ("train", "nuscenes", ("train.devices=1", "train.accelerator=cpu")),  # docs/nuscenes.md: "runs it on a CPU"
]

# What cannot run here: (document, a pattern of the command, why). Each entry must match a command of its
# document (so the list cannot go stale); the dynflowdrive words of a multi-process line are still parsed and
# composed, so a stale flag or key fails.
ALLOWED: list[tuple[str, str, str]] = [
    ("README.md", r"^pip install -c constraints\.txt -e \.$", "installs the package (.ci/run installs it in a "
     "fresh virtual environment)"),
    ("README.md", r'^pip install -c constraints\.txt -e "\.\[dev,nuscenes,ode\]"$', "the test install, which "
     ".ci/run runs verbatim (test_ci_runs_the_readme_test_command)"),
    ("README.md", r"^python -m pytest -q$", "the test suite this test is part of, which .ci/run runs"),
    ("docs/nuscenes.md", r'^pip install -c constraints\.txt -e "\.\[nuscenes\]"', "an install; the [nuscenes] "
     "extra is part of the README's test install"),
    ("docs/quickstart.md", r"^dynflowdrive train .*train\.devices=4", "4 GPUs (two CPU processes of DDP are "
     "tests/test_reliability.py's)"),
    ("docs/quickstart.md", r"^torchrun ", "several processes on GPUs (torchrun)"),
    ("docs/quickstart.md", r"^RESUME=", "the SLURM batch script's requeue check, read by its srun line"),
    ("docs/quickstart.md", r"^srun ", "a SLURM allocation of 2 nodes x 4 GPUs"),
    ("docs/navsim.md", r"^python \$NAVSIM_DEVKIT_ROOT/", "the NavSim devkit and its data (tests/test_navsim.py "
     "runs the agent's builders on the stand-ins)"),
]


@dataclass(frozen=True)
class Command:
    """One shell command of a document: where it starts and its text (continuations joined, comment dropped)."""

    document: str
    line: int
    text: str

    @property
    def words(self) -> tuple[str, ...]:
        return tuple(shlex.split(self.text))

    def __str__(self) -> str:
        return f"{self.document}:{self.line}: `{self.text}`"


def relative(path: Path) -> str:
    return path.relative_to(ROOT).as_posix()


def fenced(path: Path) -> list[tuple[str, int, str]]:
    """The document's fenced blocks: (language, line of the block's first content line, content)."""
    text = path.read_text()
    return [(m.group(1), text.count("\n", 0, m.start(2)) + 1, m.group(2)) for m in FENCE.finditer(text)]


def uncommented(line: str) -> str:
    """The line without its trailing ``# comment`` (a ``#`` that starts a word outside quotes)."""
    for match in re.finditer(r"(^|\s)#", line):
        before = line[:match.start()]
        if before.count("'") % 2 == 0 and before.count('"') % 2 == 0:
            return before.rstrip()
    return line.rstrip()


def commands_of(document: str, first_line: int, block: str) -> list[Command]:
    """A block's commands: ``\\`` continuations joined, comments and blank lines dropped, ``&&`` split."""
    found, pending, start = [], "", first_line
    for number, line in enumerate(block.splitlines(), start=first_line):
        if not pending:
            start = number
        if line.rstrip().endswith("\\"):
            pending += line.strip()[:-1].strip() + " "
            continue
        text, pending = uncommented(pending + line.strip()).strip(), ""
        for part in filter(None, (p.strip() for p in and_list(text))):
            found.append(Command(document, start, part))
    return found


def and_list(text: str) -> list[str]:
    """``A && B`` as [A, B]; an ``&&`` inside ``$( )`` or quotes belongs to its word."""
    parts, start = [], 0
    for match in re.finditer(r" && ", text):
        before = text[start:match.start()]
        if before.count("(") == before.count(")") and before.count("'") % 2 == 0 and before.count('"') % 2 == 0:
            parts.append(before)
            start = match.end()
    return [*parts, text[start:]]


def documented(path: Path, languages: tuple[str, ...] | None = ("bash",)) -> list[Command]:
    """Every command of the document's blocks fenced in one of ``languages`` (None: every block), in order."""
    return [command for language, line, block in fenced(path) if languages is None or language in languages
            for command in commands_of(relative(path), line, block)]


def allowed(command: Command) -> str | None:
    """Why ``command`` does not run here, or None."""
    return next((why for doc, pattern, why in ALLOWED if doc == command.document and re.search(pattern, command.text)),
                None)


def is_value(word: str) -> bool:
    """A GROUP=NAME or section.key=value word."""
    return "=" in word and not word.startswith("-")


def shrunk(words: tuple[str, ...]) -> list[str]:
    """``dynflowdrive SUB ...`` as the argv of ``main`` with SHRINK's words: values right after the command's own
    (so they win, and the words stay together as the parser wants them), options at the end."""
    argv = list(words[1:])
    text = shlex.join(words)
    extra = [w for sub, pattern, ws in SHRINK if sub == argv[0] and (pattern is None or re.search(pattern, text))
             for w in ws]
    own = [i for i, w in enumerate(argv) if is_value(w)]
    at = own[-1] + 1 if own else next((i for i, w in enumerate(argv) if w.startswith("-")), len(argv))
    return [*argv[:at], *filter(is_value, extra), *argv[at:], *(w for w in extra if not is_value(w))]


# ---------------------------------------------------------------------------------------------------------------
# What a document asks for before its commands, besides them (its non-shell steps)


def nuscenes_dataroot(work: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """docs/nuscenes.md's dataroot ``data/nuscenes``: a tiny synthetic world exported as nuScenes v1.0
    (tests/test_nuscenes.py's fixture) stands in for the download; the pretrained weights its train command names
    are stand-ins of their layouts (torchvision's ResNet-50, an AutoencoderKL), random weights."""
    pytest.importorskip("nuscenes")
    import torch
    import torchvision

    from dynflowdrive.config import VaeConfig, WorldConfig
    from dynflowdrive.data.nuscenes.export import export_nuscenes
    from dynflowdrive.data.synthetic.generate import generate_dataset
    from dynflowdrive.model.world_features import build_small_vae

    generate_dataset(work / "world", WorldConfig(train_scenes=1, val_scenes=1, scene_seconds=6.0, workers=1), seed=0,
                     progress=False)
    export_nuscenes(work / "world", work / "data" / "nuscenes", "v1.0-trainval", progress=False)
    (work / "weights").mkdir()
    torch.save(torchvision.models.resnet50().state_dict(), work / "weights" / "resnet50_imagenet.pth")
    build_small_vae(VaeConfig(), seed=0).save_pretrained(work / "weights" / "sd_vae")


def extending_world_model(work: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """docs/extending.md's steps 1-3: its module imported and its line added to WORLD_MODELS, its YAML file in a
    folder of one's own, passed as --config-dir (the page's other way to step 3)."""
    from dynflowdrive.model.world_models import WORLD_MODELS

    blocks = {language: block for language, _, block in reversed(fenced(ROOT / "docs" / "extending.md"))}
    module_path = work / "linear_world_model.py"
    module_path.write_text(blocks["python"])
    spec = importlib.util.spec_from_file_location("linear_world_model", module_path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    monkeypatch.setitem(WORLD_MODELS, "linear", module.LinearWorldModel)
    (work / "groups" / "world_model").mkdir(parents=True)
    (work / "groups" / "world_model" / "linear.yaml").write_text(blocks["yaml"])


SETUP = {"docs/nuscenes.md": nuscenes_dataroot, "docs/extending.md": extending_world_model}


# ---------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("path", [pytest.param(p, id=relative(p)) for p in DOCUMENTS if documented(p)])
def test_the_documents_commands_run_in_order(path, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    name = relative(path)
    if name in SETUP:
        SETUP[name](tmp_path, monkeypatch)
    ran = 0
    for command in documented(path):
        if allowed(command):
            continue
        assert command.words[0] == "dynflowdrive", f"{command}: neither a dynflowdrive command nor in ALLOWED"
        argv = shrunk(command.words)
        assert main(argv) == 0, f"{command} failed (run as dynflowdrive {shlex.join(argv)})"
        ran += 1
    assert ran > 0, f"{name}: no command ran"


def test_a_block_reads_as_a_shell_reads_it():
    block = ("# a comment\n\ndynflowdrive train a=1 \\\n  --out 'runs #1'   # trailing\n"
             "X=$(test -f f && echo --resume) && dynflowdrive main\n")
    commands = commands_of("doc.md", 5, block)
    assert [(c.line, c.text) for c in commands] == [(7, "dynflowdrive train a=1 --out 'runs #1'"),
                                                     (9, "X=$(test -f f && echo --resume)"), (9, "dynflowdrive main")]
    assert commands[0].words == ("dynflowdrive", "train", "a=1", "--out", "runs #1")
    # the shrink's values follow the command's own, its options go last
    assert shrunk(("dynflowdrive", "train", "scale=default", "train.max_steps=50", "--out", "r"))[:4] == [
        "train", "scale=default", "train.max_steps=50", "train.max_steps=2"]
    assert shrunk(("dynflowdrive", "visualize", "--checkpoint", "c", "--out", "o")) == [
        "visualize", "--checkpoint", "c", "--out", "o", "--samples", "2"]
    assert shrunk(("dynflowdrive", "inspect", "--data", "data/small")) == ["inspect", "--data", "data/small"]


def test_every_allowed_command_is_still_documented():
    for document, pattern, why in ALLOWED:
        shown = documented(ROOT / document, languages=None)  # fenced bash, or text where it only shows the line
        assert any(re.search(pattern, c.text) for c in shown), \
            f"ALLOWED ({why}): {document} no longer holds a command matching {pattern!r}"


def test_every_shrink_row_applies_to_a_documented_command():
    everything = [c for p in DOCUMENTS for c in documented(p) if c.words[0] == "dynflowdrive"]
    for sub, pattern, words in SHRINK:
        assert any(c.words[1] == sub and (pattern is None or re.search(pattern, c.text)) for c in everything), \
            f"SHRINK row {sub} {pattern} {words} matches no documented command"


def test_multi_process_lines_parse_and_compose():
    """The commands that need GPUs or a cluster cannot run here; their dynflowdrive words still must parse, and
    their config compose."""
    parser = build_parser()
    checked = 0
    for path in DOCUMENTS:
        for command in documented(path):
            words = list(command.words)
            start = next((i + 1 for i, w in enumerate(words) if w in ("dynflowdrive", "dynflowdrive.cli")), None)
            if not allowed(command) or start is None:
                continue
            argv = [w for w in words[start:] if not w.startswith("$")]  # $RESUME: --resume or nothing
            try:
                args = parser.parse_args(argv)
            except SystemExit:
                pytest.fail(f"{command}: its dynflowdrive words do not parse: {shlex.join(argv)}")
            if hasattr(args, "overrides"):
                compose(args.overrides, args.config, tuple(args.config_dir))
            checked += 1
    assert checked > 0


def test_no_other_fence_hides_a_command():
    for path in DOCUMENTS:
        for language, line, block in fenced(path):
            if language not in SHELL_LIKE:
                continue
            for number, text in enumerate(block.splitlines(), start=line):
                assert not COMMAND_LINE.match(text), (f"{relative(path)}:{number}: a command in a block fenced "
                                                       f"{'```' + language!r}; fence it ```bash to run it: {text}")


def test_ci_runs_the_readme_test_command():
    """.ci/run reads its command from the README's second bash block; it is the README's test install."""
    ci = (ROOT / ".ci" / "run").read_text()
    reading = next(line for line in ci.splitlines() if line.startswith('command="$('))
    read = subprocess.run(["bash", "-c", f'{reading} && printf %s "$command"'], cwd=ROOT, capture_output=True,
                          text=True, check=True).stdout
    install = [c for c in documented(ROOT / "README.md") if c.words[:2] == ("pip", "install")]
    assert len(install) == 2 and read.startswith(f"{install[1].text} && ")
    assert 'bash -c "$command"' in ci
