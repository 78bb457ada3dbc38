"""The task registry, the abstract env interface and the mujoco / mujoco-mjx version check."""

import pytest

from sarm_jax.envs import base, cube_lift, make_env, registry, unload, versions


def test_registry_lists_both_tasks():
    assert registry.ALL_ENVS == ("cube_lift", "unload")
    assert registry.get_default_config("unload").n_cubes == 3
    cfg = registry.get_default_config("cube_lift")
    cfg.max_steps = 7  # a copy: the next lookup is unchanged
    assert registry.get_default_config("cube_lift").max_steps == 1000


def test_load_applies_overrides():
    env = registry.load("unload", config_overrides={"n_cubes": 2, "hold_steps": 3})
    assert type(env) is unload.Unload and isinstance(env, base.Env)
    assert env.n_cubes == 2 and env.config.hold_steps == 3 and len(env.protocols["sparse"]) == 4
    lift = make_env("cube_lift", max_steps=40)
    assert type(lift) is cube_lift.CubeLift and lift.config.max_steps == 40
    assert lift.action_size == base.ACTION_SIZE
    sizes = lift.observation_size
    assert sizes["joint_state"] == (base.JOINT_STATE_SIZE,) and sizes["cube_pos"] == (1, 3)
    assert sizes["privileged"] == (22,)
    cfg = registry.get_default_config("cube_lift")
    cfg.hold_steps = 4
    assert registry.load("cube_lift", cfg, {"max_steps": 50}).config.to_dict() == dict(cfg.to_dict(), max_steps=50)
    assert cfg.max_steps == 1000  # the caller's config is not modified


def test_unknown_task_and_field_are_named():
    with pytest.raises(ValueError, match=r"unknown task 'lift'; expected one of \['cube_lift', 'unload'\]"):
        registry.load("lift")
    with pytest.raises(ValueError, match="unknown task 'lift'"):
        registry.get_default_config("lift")
    with pytest.raises(ValueError, match=r"task 'unload' has no config field 'n_cube' \(fields: .*'n_cubes'"):
        registry.load("unload", config_overrides={"n_cube": 2})
    with pytest.raises(ValueError, match="has no config field 'horizon'"):
        make_env("cube_lift", horizon=5)


def test_abstract_bases_cannot_be_instantiated():
    with pytest.raises(TypeError, match="abstract"):
        base.Env()
    with pytest.raises(TypeError, match="abstract.*(sample_qpos|transition)"):
        base.ManipulationEnv(cube_lift.default_config(), None)

    class NoTransition(base.ManipulationEnv):
        def sample_qpos(self, rng):
            raise AssertionError

    with pytest.raises(TypeError, match="transition"):
        NoTransition(cube_lift.default_config(), None)


@pytest.fixture
def fake_versions(monkeypatch):
    def install(mujoco, mjx):
        monkeypatch.setattr(versions, "installed_version", {"mujoco": mujoco, "mujoco-mjx": mjx}.get)

    return install


def test_version_check_accepts_matching_minor(fake_versions):
    assert versions.check_mujoco_versions()  # the installed pair
    fake_versions("3.17.0", "3.17.0")
    assert versions.check_mujoco_versions() == "3.17.0"
    fake_versions("3.17.1", "3.17.0")  # patch releases may differ
    assert versions.check_mujoco_versions() == "3.17.1"


def test_version_check_rejects_mismatch(fake_versions):
    fake_versions("4.1.0", "3.17.0")
    with pytest.raises(ImportError) as e:
        versions.check_mujoco_versions()
    assert str(e.value) == (
        "mujoco 4.1.0 and mujoco-mjx 3.17.0 are installed, but MJX needs both at the same major.minor "
        "version (a mismatched pair fails in mjx.put_model); install matching versions, e.g. "
        "`pip install -r requirements.lock` or `pip install mujoco==3.17.0 mujoco-mjx==3.17.0`"
    )
    fake_versions("3.1.0", "3.17.0")  # 3.1 is not a prefix match for 3.17
    with pytest.raises(ImportError, match="mujoco 3.1.0 and mujoco-mjx 3.17.0"):
        versions.check_mujoco_versions()
    fake_versions("3.17.0", None)
    with pytest.raises(ImportError, match=r"mujoco-mjx \(not installed\).*mujoco==3.17.0 mujoco-mjx==3.17.0"):
        versions.check_mujoco_versions()


def test_importing_the_envs_prints_no_warp_notes():
    import subprocess
    import sys
    from pathlib import Path

    # A fresh interpreter: this one imported mujoco.mjx already.  The notes go to stdout.
    code = ("import sarm_jax.envs.base, mujoco.mjx.warp as w\n"
            "print('without warp' if not w.WARP_INSTALLED else 'with warp')")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                       cwd=Path(__file__).resolve().parents[2])
    assert r.returncode == 0, r.stderr
    assert r.stdout == "without warp\n"  # the case in which mujoco-mjx prints its notes
