"""benchmarks.env_ab: a commit's envs/ loads as its own package beside the working tree's, and bad refs are refused."""
import jax
import pytest

from benchmarks import env_ab
from envs import env as env_lib


def test_a_commits_envs_load_apart_from_the_tree(sp):
    env, tasks, types = env_ab.load_envs("HEAD", "t0")
    assert env.__name__ == "envs_t0.env" and env is not env_lib and tasks.__name__ == "envs_t0.tasks"
    tsp = types.StaticEnvParams(**{f: getattr(sp, f) for f in sp.__dataclass_fields__})
    state, ts = jax.jit(lambda k: env.reset(k, tasks.task_params("wooden_pickaxe"), tsp))(jax.random.PRNGKey(0))
    assert state.blocks.shape == tsp.shape and ts.observation.blocks.shape == tsp.window


def test_a_ref_that_is_no_commit_is_refused(capsys):
    with pytest.raises(SystemExit):
        env_ab.main(["--ref", "no-such-commit-xyz"])
    assert "no-such-commit-xyz" in capsys.readouterr().err


def test_an_out_that_is_a_directory_is_refused(tmp_path, capsys):
    with pytest.raises(SystemExit):
        env_ab.main(["--ref", "HEAD", "--out", str(tmp_path)])
    assert "is a directory" in capsys.readouterr().err
