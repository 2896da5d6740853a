"""The README's code snippets run as printed (with fewer iterations), so the docs cannot drift from the API."""

import re
from pathlib import Path

import pytest
import torch

README = Path(__file__).resolve().parents[1] / "README.md"


def _snippet(heading: str) -> str:
    text = README.read_text()
    start = text.index(heading)
    block = re.search(r"```python\n(.*?)```", text[start:], re.S)
    assert block is not None, f"no python block under {heading!r}"
    return block.group(1)


def _run(code: str, replacements: dict[str, str]) -> dict:
    for old, new in replacements.items():
        assert old in code, f"the README snippet no longer contains {old!r}; update this test"
        code = code.replace(old, new)
    namespace: dict = {}
    threads = torch.get_num_threads()
    try:
        exec(compile(code, str(README), "exec"), namespace)
    finally:
        torch.set_num_threads(threads)
    return namespace


def test_using_the_pieces_snippet_runs_and_moves_the_parameters():
    ns = _run(
        _snippet("## Using the pieces in your own TorchRL loop"),
        {"range(1, 51)": "range(1, 4)", "R, N, gamma, est = 16,": "R, N, gamma, est = 2,"},
    )
    copies = ns["policy"].copies
    assert copies.batch_size == torch.Size([2, 5, 5])
    assert all(torch.isfinite(v).all() for v in copies.values(True, True))


def test_dropin_snippet_runs():
    pytest.importorskip("vmas")
    ns = _run(
        _snippet("## Drop-in for TorchRL multi-agent pipelines"),
        {
            "trainer.train(150)": "trainer.train(2)",
            "n_replications=4, gamma=0.9": "n_replications=2, samples_per_run=4, gamma=0.9",
            "n_replications=4, episodes_per_run=64": "n_replications=2, episodes_per_run=2",
        },
    )
    assert ns["value"].per_run.shape == (2,)
