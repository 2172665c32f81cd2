import pytest

from service.settings import Settings


def test_environment_is_read_and_overrides_win():
    env = {"REACHCAST_MAX_QUEUE": "3", "REACHCAST_MAX_WAIT_MS": "2.5", "REACHCAST_API_KEY": "k",
           "REACHCAST_WARMUP": "false", "REACHCAST_CHECKPOINT": "/a"}
    s = Settings.from_env(env, checkpoint="/b")
    assert (s.max_queue, s.max_wait_ms, s.api_key, s.warmup, s.checkpoint) == (3, 2.5, "k", False, "/b")


def test_bad_values_are_refused_without_echoing_them():
    with pytest.raises(ValueError) as err:
        Settings.from_env({"REACHCAST_MAX_AGENTS": "secret-ish"})
    assert "secret-ish" not in str(err.value)
    with pytest.raises(ValueError):
        Settings(max_queue=0)
