"""run.same_episodes: ablation variants with the live slots of an earlier variant are not re-played."""
from types import SimpleNamespace

import numpy as np

from envs import content
from experiments import config as cfg_lib, run
from moec_jax import adapt


def test_variants_with_equal_live_slots_share_the_earlier_episode():
    tags = [content.tag_id(t) for t in ("logs", "iron_ore", "dandelion")]
    memory = SimpleNamespace(valid=np.array([True, True, True, False]), g=np.array(tags + [0]))
    cfg = cfg_lib.apply_overrides(cfg_lib.preset("default"), ["ablations=groups,memory_size"])
    todo = sorted(run.variants(cfg, None), key=lambda nh: not adapt.is_plain(nh[1], "all"))  # run_evaluations' order
    proto = lambda how: how.get("protocol", cfg.protocol)  # noqa: E731
    same = adapt.same_episodes(todo, memory, cfg.seed, proto)
    # By hand: one log, one iron and one dandelion expert (dandelion is in no group of Table 2).
    assert same["moec_mem_0"] == "base"  # Fig. 3's 0 % point is the empty memory
    assert same["moec_mem_100"] == "moec" and same["moec_mem_80"] == "moec"  # round(0.8 * 2) = 2: every expert
    assert same["moec_mem_20"] == "moec_w_log"  # round(0.2 * 2) = 0: the log expert alone
    # 40 % and 60 %: round(0.8) = round(1.2) = 1 of the two non-log experts, the same one (one permutation);
    # with the iron expert that is moec_w_iron's memory (log + iron), with the dandelion one a memory of its own.
    if adapt.size_mask(memory, 0.4, cfg.seed)[1]:
        assert same["moec_mem_40"] == same["moec_mem_60"] == "moec_w_iron"
    else:
        assert "moec_mem_40" not in same and same["moec_mem_60"] == "moec_mem_40"
    assert same["moec_w_stone"] == "moec_w_log"  # no cobblestone expert
    assert {same[f"moec_w_{g}"] for g in ("redstone", "gold", "diamond")} == {"moec_w_iron"}
    # Distinct episodes keep their own evaluation, and a protocol is never shared across.
    for name in ("moec", "base", "moec@rerun", "base@rerun", "moec_w_log", "moec_w_iron"):
        assert name not in same
    shared = {f"moec_mem_{p}" for p in (0, 20, 60, 80, 100)} | {f"moec_w_{g}" for g in ("stone", "redstone", "gold", "diamond")}
    assert set(same) == shared | ({"moec_mem_40"} if "moec_mem_40" in same else set())
