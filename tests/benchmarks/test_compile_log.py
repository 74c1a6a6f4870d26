"""benchmarks.compile_log: XLA compile time from a JAX_LOG_COMPILES=1 log, by hand."""
import gzip
import json

import pytest

from benchmarks import compile_log


def test_compile_log_sums_jax_compile_lines_by_hand(tmp_path, capsys):
    text = ("WARNING:jax._src.dispatch:Finished XLA compilation of jit(step) in 27.5 sec\n"
            "adapt:  3%|  | 250/9.00k\rWARNING:jax._src.dispatch:Finished XLA compilation of jit(<lambda>) in 0.25 sec\n"
            "WARNING:jax._src.dispatch:Finished tracing + transforming step for pjit in 9.0 sec\n")
    assert compile_log.compile_times(text) == {"compile_s": 27.75, "programs": 2, "over": [["jit(step)", 27.5]]}
    log = tmp_path / "run.log"
    log.write_text(text)
    assert compile_log.main([str(log)]) == 0
    assert json.loads(capsys.readouterr().out)[str(log)]["programs"] == 2
    gz = tmp_path / "run.log.gz"
    gz.write_bytes(gzip.compress(text.encode()))
    assert compile_log.main([str(gz)]) == 0
    assert json.loads(capsys.readouterr().out)[str(gz)]["compile_s"] == 27.75
    with pytest.raises(SystemExit):
        compile_log.main([str(tmp_path / "missing.log")])
    assert "no such log file" in capsys.readouterr().err
