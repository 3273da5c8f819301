"""``python -m tbmsim stream``'s refusals: one line on stderr and exit 1 (the service side of
the stream is run in tests/test_site_loop.py)."""

from __future__ import annotations

import socket

from tbmsim.__main__ import main


def _closed_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def test_no_service_is_one_line_and_exit_1(capsys):
    url = f"http://127.0.0.1:{_closed_port()}"
    assert main(["stream", "--url", url, "--tbm-id", "T-1", "--strokes", "3"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("python -m tbmsim stream: error: POST ") and "/recommend" in err
    assert len(err.splitlines()) == 1


def test_more_strokes_than_the_site_bores_is_refused(capsys, tmp_path):
    from tbmsim.config import SiteConfig, save_config

    save_config(SiteConfig(cutterhead_diameter=1.0, strokes_per_episode=40), tmp_path / "s.yaml")
    assert main(["stream", "--site", str(tmp_path / "s.yaml"), "--tbm-id", "T-1",
                 "--strokes", "41"]) == 1
    err = capsys.readouterr().err.strip()
    assert "--strokes: must be 1 to the site's strokes_per_episode (40)" in err
