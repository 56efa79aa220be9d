"""The qcsane command: train / info / evaluate / bench smoke tests and one-line errors."""

from __future__ import annotations

import json
import os

import pytest

from qcsane import __version__
from qcsane.cli import build_parser, main
from qcsane.cli.common import config_from_args
from qcsane.files import read_csv

TRAIN = [
    "train",
    "--env",
    "InvertedPendulum-v5",
    "--variant",
    "popsan",
    "--hidden-sizes",
    "16",
    "16",
    "--total-steps",
    "200",
    "--steps-per-epoch",
    "100",
    "--start-steps",
    "60",
    "--update-after",
    "50",
    "--update-every",
    "25",
    "--batch-size",
    "16",
    "--replay-size",
    "500",
    "--num-test-episodes",
    "2",
    "--max-ep-len",
    "100",
    "--device",
    "cpu",
    "--backend",
    "stacked",
]


@pytest.mark.slow
def test_train_info_evaluate_resume(tmp_path, capsys) -> None:
    out = tmp_path / "run"
    assert main(TRAIN + ["--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "run directory" in printed
    # not a terminal: progress comes as plain lines, no redraws
    assert "train: step 100/200" in printed and "\x1b" not in printed and "\r" not in printed
    cfg = json.loads((out / "config.json").read_text())["config"]
    assert cfg["hidden_sizes"] == [16, 16] and cfg["critic_loss"] == "mse" and cfg["epochs"] == 2
    assert main(["info", str(out)]) == 0
    assert "2 epochs" in capsys.readouterr().out
    assert main(["evaluate", str(out), "--episodes", "2", "--json"]) == 0
    printed = capsys.readouterr().out
    assert "agent 0 (selected)" in printed and json.loads(printed.strip().splitlines()[-1])["returns"]
    # an existing run directory is refused with one line
    assert main(TRAIN + ["--out", str(out)]) == 2
    assert "exists; continue it (--resume) or replace it (--overwrite)" in capsys.readouterr().err
    # resume of a finished run trains no further and keeps its metrics
    metrics = read_csv(out / "metrics.csv")
    assert main(["train", "--resume", str(out), "--no-progress"]) == 0
    assert read_csv(out / "metrics.csv") == metrics
    # with a larger budget it goes on from there: the first epochs stay as they were
    assert main(["train", "--resume", str(out), "--no-progress", "--total-steps", "300"]) == 0
    longer = read_csv(out / "metrics.csv")
    assert longer[:2] == metrics and [r["step"] for r in longer] == ["100", "200", "300"]
    # flags that would change the recorded settings are refused, by name
    assert main(["train", "--resume", str(out), "--seed", "3", "--n-agents", "2"]) == 2
    assert "remove --n-agents, --seed" in capsys.readouterr().err


def test_flags_override_config_file_which_overrides_the_variant(tmp_path) -> None:
    (tmp_path / "base.yaml").write_text("n_agents: 4\nquantiles: [0.1, 0.9]\nseed: 3\n")
    args = build_parser().parse_args(
        [
            "train",
            "--env",
            "X",
            "--config",
            str(tmp_path / "base.yaml"),
            "--seed",
            "5",
            "--quantiles",
            "0.2",
            "0.8",
            "0.5",
        ]
    )
    cfg, runtime = config_from_args(args)
    assert (cfg.n_agents, cfg.seed, cfg.quantiles) == (4, 5, (0.2, 0.8, 0.5))
    args = build_parser().parse_args(["train", "--variant", "sac", "--total-steps", "25000"])
    cfg, _ = config_from_args(args)
    assert (cfg.actor, cfg.epochs) == ("mlp", 3)
    # a run's config.json works as a config file; the runtime comes from its flags alone
    (tmp_path / "run.json").write_text('{"config": {"seed": 1}, "runtime": {"device": "cpu"}}')
    args = build_parser().parse_args(["train", "--config", str(tmp_path / "run.json"), "--backend", "stacked"])
    cfg, runtime = config_from_args(args)
    assert cfg.seed == 1 and (runtime.device, runtime.backend) == ("auto", "stacked")


@pytest.mark.parametrize(
    "argv, message",
    [
        (["train", "--env", "CartPole-v1", "--out", "{tmp}/a"], "action space must be a 1-D Box"),
        (["train", "--env", "Nope-v0", "--out", "{tmp}/b"], "is not a registered Gymnasium id"),
        (["train", "--env", "InvertedPendulum-v5", "--n-agents", "0", "--out", "{tmp}/c"], "n_agents"),
        (["train", "--env", "InvertedPendulum-v5", "--quantiles", "0.1", "1.5", "--out", "{tmp}/d"], "quantiles"),
        (["train", "--resume", "{tmp}/none"], "there is no run directory"),
        (["evaluate", "{tmp}/none.pt"], "no model"),
        (["info", "{tmp}"], "not a run directory"),
        (["bench", "--batch", "0"], "--batch must be at least 1"),
        (["train", "--env", "InvertedPendulum-v5", "--threads", "0", "--out", "{tmp}/e"], "--threads must be"),
        (["train", "--env", "InvertedPendulum-v5", "--total-steps", "0", "--out", "{tmp}/f"], "--total-steps"),
    ],
)
def test_bad_input_gives_one_clear_error(tmp_path, capsys, argv, message) -> None:
    assert main([a.replace("{tmp}", str(tmp_path)) for a in argv]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1, err


def test_enumerated_fields_offer_their_choices(capsys) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["train", "--env", "X", "--critic-loss", "huber"])
    assert exit_info.value.code == 2
    assert "invalid choice: 'huber'" in capsys.readouterr().err


def test_version_and_user_facing_help(capsys) -> None:
    with pytest.raises(SystemExit):
        main(["--version"])
    assert capsys.readouterr().out.strip() == f"qcsane {__version__}"
    with pytest.raises(SystemExit):
        main(["--help"])
    text = capsys.readouterr().out
    assert "QC_SANE" in text and "robustness" in text and "thin function" not in text


def test_a_bug_shows_its_traceback_and_exit_status_1(monkeypatch, capsys) -> None:
    import qcsane.cli.evaluate as evaluate

    def broken(args):
        raise ZeroDivisionError("boom")

    monkeypatch.setattr(evaluate, "cmd_info", broken)
    assert main(["info", "anything"]) == 1
    err = capsys.readouterr().err
    assert "Traceback" in err and "ZeroDivisionError: boom" in err and "a bug" in err


@pytest.mark.slow
def test_bench_json_has_the_documented_keys(capsys) -> None:
    argv = [
        "bench",
        "--n-agents",
        "2",
        "--obs-dim",
        "4",
        "--act-dim",
        "1",
        "--batch",
        "16",
        "--repeats",
        "1",
        "--inner",
        "1",
        "--backends",
        "stacked",  # compiled backends' speed is no key of its own; their math: test_kernels, test_precision
        "--precision",
        "fp32",
        "bf16",
        "--json",
    ]
    assert main(argv) == 0
    result = json.loads(capsys.readouterr().out)
    for key in (
        "fast_ms_per_update",
        "reference_ms_per_update",
        "variants_ms_per_update",
        "precision",
        "speedup",
        "gflop_per_update",
        "achieved_gflops",
        "peak_gflops",
        "acting_latency_ms",
        "device",
        "threads",
        "torch",
    ):
        assert key in result, key
    assert result["gflop_per_update"] > 0 and result["precision"] == ["fp32", "bf16"]
    variants = {"stacked/fp32", "stacked/bf16"}  # backend x precision
    assert set(result["variants_ms_per_update"]) == set(result["speedup"]) == variants
    assert all(v > 0 for v in result["speedup"].values())


@pytest.mark.slow
def test_video_of_the_selected_agent(tmp_path) -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")
    import gymnasium as gym

    try:
        env = gym.make("InvertedPendulum-v5", render_mode="rgb_array")
        env.reset(seed=0)
        env.render()
        env.close()
    except Exception as exc:  # no EGL/OSMesa on this machine
        pytest.skip(f"MuJoCo cannot render here: {exc}")
    from qcsane import QCSANE, Config
    from qcsane.evaluation import evaluate_agents, evaluation_episodes
    from qcsane.studies.figures.video import ActionRecorder, record_video

    agent = QCSANE("InvertedPendulum-v5", Config.preset("sac", hidden_sizes=(8, 8), max_ep_len=20), device="cpu")
    recorder = ActionRecorder(agent.selected * 2)
    returns, _ = evaluate_agents(agent, agent.env_id, 2, 0, observer=recorder)
    path = tmp_path / "v.mp4"
    replayed = record_video("InvertedPendulum-v5", recorder.actions, path, evaluation_episodes(1, 1, 0)[0].seed, 20)
    assert replayed == returns[agent.selected][0] == recorder.total  # the video shows the evaluated episode
    assert path.stat().st_size > 1000
    import imageio.v2 as imageio

    frames = imageio.mimread(path)
    assert 2 <= len(frames) <= 21


@pytest.mark.slow
def test_ctrl_c_of_train_exits_130_without_a_done_line(tmp_path, user_envs, monkeypatch, capsys) -> None:
    monkeypatch.setenv("QCSANE_TEST_FAULT", "sigint")
    monkeypatch.setenv("QCSANE_TEST_FAULT_SEED", "0")
    monkeypatch.setenv("QCSANE_TEST_FAULT_STEP", "20")
    run = tmp_path / "run"
    argv = ["train", "--env", f"{user_envs}:Fragile-v0", "--variant", "sac", "--out", str(run), "--no-progress"]
    argv += ["--total-steps", "300", "--steps-per-epoch", "100", "--start-steps", "50", "--update-after", "50"]
    argv += ["--batch-size", "16", "--hidden-sizes", "8", "8", "--num-test-episodes", "1", "--backend", "stacked"]
    assert main([*argv, "--no-tensorboard"]) == 130
    out, err = capsys.readouterr()
    assert "done:" not in out and "interrupted at step 20 of 300; continue with --resume" in err
    monkeypatch.delenv("QCSANE_TEST_FAULT")
    assert main(["train", "--resume", str(run), "--no-progress"]) == 0
    assert "done: step 300" in capsys.readouterr().out


@pytest.mark.slow
def test_info_shows_the_budget_of_the_last_resume_and_a_budget_inside_an_epoch_continues_exactly(
    tmp_path, capsys
) -> None:
    """--total-steps 150 in epochs of 100 stops at 150 without a test there; --resume to 250 continues it, and
    is the run that went to 250 at once."""
    run, once = tmp_path / "run", tmp_path / "once"
    argv = ["train", "--env", "Pendulum-v1", "--variant", "sac", "--no-progress", "--no-tensorboard"]
    argv += ["--steps-per-epoch", "100", "--start-steps", "50", "--update-after", "50"]
    argv += ["--batch-size", "16", "--hidden-sizes", "8", "8", "--num-test-episodes", "1", "--backend", "stacked"]
    assert main([*argv, "--out", str(run), "--total-steps", "150"]) == 0
    out = capsys.readouterr().out
    assert "stopped at step 150, inside an epoch: the last test round was at step 100" in out
    assert main(["info", str(run)]) == 0
    assert "step 150 of 150" in capsys.readouterr().out
    assert [r["step"] for r in read_csv(run / "metrics.csv")] == ["100"]
    assert main(["train", "--resume", str(run), "--total-steps", "250", "--no-progress"]) == 0
    assert main([*argv, "--out", str(once), "--total-steps", "250"]) == 0
    assert main(["info", str(run)]) == 0
    assert "step 250 of 250" in capsys.readouterr().out

    def rows(where):
        return [{k: v for k, v in r.items() if k not in ("time_s", "fps")} for r in read_csv(where / "metrics.csv")]

    assert [r["step"] for r in rows(run)] == ["100", "200"] and rows(run) == rows(once)


@pytest.mark.slow
def test_first_update_is_timed_in_new_processes_with_their_own_cache(tmp_path, monkeypatch) -> None:
    """The machinery of bench --first-update (stacked: nothing to compile; cold and warm take under a minute)."""
    from qcsane.bench import first_update_cold_warm

    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "mine"))
    problem = {"n_agents": 2, "quantiles": 3, "obs_dim": 4, "act_dim": 1, "batch": 8}
    times = first_update_cold_warm(problem, "stacked", "fp32", "cpu")
    assert set(times) == {"cold", "warm"} and all(0 < t < 60 for t in times.values())
    assert not (tmp_path / "mine").exists()  # the user's cache is not touched
    with pytest.raises(RuntimeError, match="first-update timing failed"):
        first_update_cold_warm(problem, "no-such-backend", "fp32", "cpu")


def test_no_flag_is_taken_for_a_longer_one(capsys) -> None:
    """argparse's prefix matching is off everywhere: --steps is no --steps-per-epoch, --total-step no --total-steps."""
    for argv in (["train", "--env", "Hopper-v5", "--steps", "3000"], ["train", "--total-step", "5"]):
        with pytest.raises(SystemExit):
            build_parser().parse_args(argv)
        assert "unrecognized arguments" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        build_parser().parse_args(["sweep", "status", "x.yaml", "--jso"])


def test_export_out_may_be_a_folder(tmp_path) -> None:
    from qcsane.cli.common import CLIError
    from qcsane.cli.export import export_path

    (tmp_path / "existing").mkdir()
    assert export_path(str(tmp_path / "existing"), "onnx") == tmp_path / "existing" / "policy.onnx"
    assert export_path(str(tmp_path / "new") + "/", "nir") == tmp_path / "new" / "actor.nir"
    assert (tmp_path / "new").is_dir() and export_path(str(tmp_path / "a.nir"), "nir") == tmp_path / "a.nir"
    with pytest.raises(CLIError, match="does not exist"):
        export_path(str(tmp_path / "nowhere" / "a.onnx"), "onnx")


@pytest.mark.slow
def test_the_compile_cache_is_where_the_docs_say_and_importing_qcsane_sets_nothing(tmp_path) -> None:
    """qcsane's compiles go to $XDG_CACHE_HOME/qcsane/torch-compile; importing qcsane (all of its public names)
    sets no environment variable, so a program's own compile keeps torch's folder until qcsane compiles."""
    import subprocess
    import sys

    code = (
        "import os, torch, qcsane\n"
        "from qcsane import QCSANE, Config, Model, Runtime\n"
        "import qcsane.cli, qcsane.sweep, qcsane.studies.analysis.report, qcsane.deploy.nir_export\n"
        "print('set on import:', 'TORCHINDUCTOR_CACHE_DIR' in os.environ)\n"
        "from qcsane.fast.kernels import Kernel\n"
        "Kernel(lambda x: (x * 2).sin())(True, torch.ones(3))\n"
        "print(os.environ['TORCHINDUCTOR_CACHE_DIR'])\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "TORCHINDUCTOR_CACHE_DIR"} | {"XDG_CACHE_HOME": str(tmp_path)}
    out = subprocess.run([sys.executable, "-c", code], env=env, check=True, timeout=600, capture_output=True, text=True)
    first, folder = out.stdout.strip().splitlines()
    assert first == "set on import: False" and folder == str(tmp_path / "qcsane" / "torch-compile")
    assert any((tmp_path / "qcsane" / "torch-compile").rglob("*"))


def test_small_trips_of_a_first_hour(tmp_path, capsys) -> None:
    """--resume of a folder that is not there; a YAML error in one line naming the file."""
    assert main(["train", "--resume", str(tmp_path / "does_not_exist")]) == 2
    assert "there is no run directory" in capsys.readouterr().err
    (tmp_path / "c.yaml").write_text("gamma: [\n")
    assert main(["train", "--env", "Pendulum-v1", "--config", str(tmp_path / "c.yaml")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f'in "{tmp_path / "c.yaml"}"' in err and "<unicode string>" not in err


def test_version_and_help_answer_without_importing_torch() -> None:
    """`qcsane --version` took 4 s: every subcommand's parser is built without the heavy modules."""
    import subprocess
    import sys

    probe = (
        "import sys\nfrom qcsane.cli import build_parser\nbuild_parser()\n"
        "heavy = sorted(m for m in ('torch', 'gymnasium', 'mujoco') if m in sys.modules)\nprint(heavy)"
    )
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


BURST = r"""
import argparse, atexit, os, signal, sys, time
import qcsane.cli as cli
# as from a terminal: a shell starts background jobs with SIGINT ignored, and Python then installs no handler
signal.signal(signal.SIGINT, signal.default_int_handler)
def slow_exit():  # an exit handler that takes a while (torch's, multiprocessing's); it says when it starts
    print("exiting", flush=True)
    time.sleep(4.0)
atexit.register(slow_exit)
def interrupted(args):
    os.kill(os.getpid(), signal.SIGINT)
    time.sleep(5)
real = cli.build_parser
def build():
    parser = real()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    sub.choices["info"].set_defaults(func=interrupted)
    return parser
cli.build_parser = build
sys.argv = ["qcsane", "info", "x"]
sys.exit(cli.main())
"""


@pytest.mark.slow
def test_a_burst_of_ctrl_c_while_exiting_prints_nothing_more() -> None:
    import signal
    import subprocess
    import sys
    import time

    proc = subprocess.Popen([sys.executable, "-c", BURST], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stdout.readline().strip() == "exiting"  # interrupted, now exiting
    for _ in range(5):
        proc.send_signal(signal.SIGINT)
        time.sleep(0.1)
    err = proc.communicate(timeout=30)[1]
    assert proc.returncode == 130 and err.strip() == "qcsane info: interrupted", err
