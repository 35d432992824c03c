"""Every command a user can type (``trainer ...``, ``runtime ...``) is run through its entry point by a test.

The commands are listed from the parsers themselves (``build_parser()`` of each console script, walking
the subparsers), so a new subcommand without an entry in COMMAND_TESTS fails here. A new command's tests go
into COMMAND_TESTS as one entry: "tool subcommand": ("tests/file.py::test_name", ...).
"""

from __future__ import annotations

import argparse
import ast
from pathlib import Path

import pytest

import quadnet.runtime.cli
import quadnet.trainer.cli

ROOT = Path(__file__).resolve().parents[1]
PARSERS = {"trainer": quadnet.trainer.cli.build_parser, "runtime": quadnet.runtime.cli.build_parser}
# command -> the tests that run it through its entry point (main([...]) in-process, or a subprocess)
COMMAND_TESTS: dict[str, tuple[str, ...]] = {
    "trainer import-dataset": (
        "tests/test_trainer_cli.py::test_import_dataset_writes_the_logs_and_counts_the_drops",
    ),
    "trainer import-xsens": ("tests/test_import_xsens.py::test_cli_writes_the_log",),
    "trainer train": (
        "tests/test_trainer_cli.py::test_train_d1_distance_writes_a_run_that_loads",
        "tests/test_displacement_cli.py::test_train_hv_displacement_writes_a_run_scored_on_both_test_flights",
    ),
    "trainer export": (
        "tests/test_trainer_cli.py::test_export_int8_writes_the_manifest_the_runtime_reads",
        "tests/test_displacement_cli.py::test_export_writes_the_displacement_entry_the_runtime_runs",
    ),
    "trainer reproduce": (
        "tests/test_reproduce.py::test_reproduce_tiny_writes_every_table_the_models_and_the_figures",
        "tests/test_displacement_cli.py::test_reproduce_only_displacement_puts_its_section_into_the_report",
        "tests/test_displacement_cli.py::test_reproduce_only_protocols_runs_the_shipped_models_through_them",
    ),
    "trainer crossval": (
        "tests/test_trainer_cli.py::test_crossval_one_fold_writes_its_report",
        "tests/test_displacement_cli.py::test_crossval_displacement_one_fold_runs_both_paths",
    ),
    "trainer stamp": (
        "tests/test_model_contract.py::test_trainer_stamp_writes_the_shipped_files_from_unstamped_copies",
    ),
    "runtime": (
        "tests/test_runtime_cli.py::test_the_demo_prints_one_line_per_epoch_and_the_summary",
        "tests/test_displacement.py::test_the_runtime_prints_the_paths_summary",
    ),
    "runtime replay": (
        "tests/test_runtime_zenoh.py::test_replay_runtime_subscriber_rda",
        "tests/test_runtime_zenoh.py::test_clean_shutdown_within_2_s_with_a_complete_recording",
    ),
    "runtime bench": ("tests/test_runtime_bench.py::test_bench_quick_writes_every_figure",),
    "runtime router": (
        "tests/test_runtime_router.py::test_two_runtimes_share_four_drones_behind_a_router_across_its_restart",
        "tests/test_runtime_router.py::test_mutual_tls_and_access_control_with_the_shipped_configs",
    ),
    "runtime bridge": (
        "tests/test_bridge_e2e.py::test_bridge_streams_four_emulated_dots_into_the_runtime",
        "tests/test_bridge_e2e.py::test_scan_lists_the_dots_in_range",
    ),
    "runtime recover": ("tests/test_recover.py::test_runtime_recover_makes_a_complete_log_that_replays",),
    "runtime mavlink": (
        "tests/test_mavlink.py::test_help_through_the_entry_point_says_the_connection_strings",
        "tests/test_mavlink_live.py::test_the_link_down_5_s_and_back",
        "tests/test_mavlink_live.py::test_vision_position_estimate_and_ardupilot_source_switching",
    ),
}


def commands(parser: argparse.ArgumentParser, prefix: str) -> list[str]:
    """``prefix`` if the parser runs something itself, and every subcommand below it."""
    found = [prefix] if parser.get_default("run") is not None else []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                found += commands(sub, f"{prefix} {name}")
    return found


def all_commands() -> list[str]:
    return [c for tool, build in PARSERS.items() for c in commands(build(), tool)]


def test_every_command_has_a_test_and_every_mapped_command_exists() -> None:
    listed = all_commands()
    assert len(listed) >= 9 and "trainer train" in listed and "runtime" in listed
    missing = [c for c in listed if c not in COMMAND_TESTS]
    assert not missing, (
        f"commands without a test through their entry point (add them to COMMAND_TESTS): {missing}"
    )
    stale = sorted(set(COMMAND_TESTS) - set(listed))
    assert not stale, f"COMMAND_TESTS names commands the parsers no longer have: {stale}"


@pytest.mark.parametrize("command", sorted(COMMAND_TESTS))
def test_the_mapped_tests_exist_and_name_the_subcommand(command: str) -> None:
    """Each mapped test is a test function of its file, and that file spells the subcommand out (the
    argument list it runs); a root command (no subcommand) is checked for the function only."""
    subcommand = command.split()[-1] if " " in command else None
    for test_id in COMMAND_TESTS[command]:
        file, _, name = test_id.partition("::")
        path = ROOT / file
        assert path.is_file(), f"{command}: {file} does not exist"
        tree = ast.parse(path.read_text())
        functions = {n.name for n in tree.body if isinstance(n, ast.FunctionDef)}
        assert name in functions, f"{command}: {file} has no test {name}"
        if subcommand is not None:
            strings = {
                n.value for n in ast.walk(tree) if isinstance(n, ast.Constant) and isinstance(n.value, str)
            }
            assert subcommand in strings, f"{command}: {file} never spells {subcommand!r} out"
