"""Every option of every command says what it does and what it defaults to.

The rule, for new options too: an option's ``--help`` line has a help text and shows
``[default: ...]`` (click's, from ``show_default``, which the ``groupmatch`` group turns on for
every command) or ``[required]``. An on/off flag (``--quiet``, ``--overwrite``) needs no
``[default: False]``: it is off unless given, which the test checks instead. Options whose
default is computed or None (``reconstruct``'s, so that ``--config`` presets can set them) write
the default into their help text, ``[default: ...]``.
"""

import click
import pytest
from click.testing import CliRunner

from groupmatch.config import DEFAULT_MAX_KEYPOINTS, Config
from groupmatch_cli.main import main


def _commands(command, path=()):
    """(path, command, context) of every command and subcommand, groups recursively."""
    ctx = click.Context(command, info_name=" ".join(path) or "groupmatch")
    yield path, command, ctx
    if isinstance(command, click.Group):
        for name in command.list_commands(ctx):
            yield from _commands(command.get_command(ctx, name), (*path, name))


COMMANDS = list(_commands(main))
NAMES = [" ".join(path) or "groupmatch" for path, _, _ in COMMANDS]


def test_walk_reaches_every_command():
    for name in ("reconstruct", "extract", "overlap", "group", "synth", "evaluate", "train"):
        assert name in NAMES
    for name in ("export", "report", "viz matches", "viz groups", "viz tracks"):
        assert name in NAMES


def _options(command, ctx):
    for param in command.get_params(ctx):
        if isinstance(param, click.Option) and not param.hidden:
            if {"--help", "--version"} & set(param.opts):  # click's own
                continue
            yield param


def _context(path, command):
    """The context a real run gives the command: a subcommand inherits show_default from the
    groupmatch group's context_settings."""
    parent = click.Context(main, info_name="groupmatch", **main.context_settings)
    return click.Context(command, info_name=path[-1] if path else "groupmatch", parent=parent)


@pytest.mark.parametrize("path, command, ctx", COMMANDS, ids=NAMES)
def test_every_option_has_help_and_a_default(path, command, ctx):
    ctx = _context(path, command)
    for option in _options(command, ctx):
        name = option.opts[-1]
        assert option.help and option.help.strip(), f"{' '.join(path)} {name}: no help text"
        _, line = option.get_help_record(ctx)
        if option.is_flag and not option.secondary_opts:
            # an on/off flag: off unless given
            default = option.get_default(ctx)
            assert default in (False, None), f"{' '.join(path)} {name} is on by default"
            continue
        assert "[default: " in line or "default: " in line or "[required]" in line, (
            f"{' '.join(path)} {name}: its help shows no default: {line!r}"
        )


def test_help_lines_print_the_defaults():
    """What a user reads: the effective defaults of reconstruct, from Config, not the None that
    lets a preset set them."""
    result = CliRunner().invoke(main, ["reconstruct", "--help"], terminal_width=1000)
    assert result.exit_code == 0, result.output
    # each option's help from its name to the next option's, lines joined as a user reads them
    text = " ".join(result.output.split())
    lines = {chunk.split()[0]: chunk for chunk in ("--" + c for c in text.split(" --")[1:])}
    config = Config()
    assert f"[default: {config.features.type}]" in lines["--features"]
    assert f"[default: {config.features.resize_max}]" in lines["--resize-max"]
    assert f"[default: {config.matcher.type}]" in lines["--matcher"]
    assert f"[default: {config.pairs.mode}]" in lines["--pairs"]
    assert f"[default: {config.mapping.mapper}]" in lines["--mapper"]
    assert f"[default: {config.seed}]" in lines["--seed"]
    assert f"[default: {config.device}]" in lines["--device"]
    kp = ", ".join(f"{k.upper()} {n}" for k, n in DEFAULT_MAX_KEYPOINTS.items())
    assert kp == "DISK 2048, SIFT 8192"
    assert f"[default: {kp}]" in lines["--max-keypoints"]


def test_max_keypoints_default_is_the_extractors():
    from groupmatch.features import disk, sift

    assert disk.default_conf["max_keypoints"] == DEFAULT_MAX_KEYPOINTS["disk"]
    assert sift.default_conf["max_keypoints"] == DEFAULT_MAX_KEYPOINTS["sift"]


def test_reconstruct_flags_not_given_leave_the_preset_alone():
    """reconstruct's value options default to None, so that only a flag given overrides a
    --config preset (the help text shows the effective default instead)."""
    command = main.commands["reconstruct"]
    ctx = command.make_context("reconstruct", ["IMAGES", "OUT"])
    values = {o.name: ctx.params[o.name] for o in _options(command, ctx) if not o.is_flag}
    assert len(values) >= 15 and "features" in values and "max_keypoints" in values
    assert values == dict.fromkeys(values), values  # every one None: the preset's value stands
