import io
import time

from hkmatch._progress import Progress


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_log_stream_gets_one_line_per_slow_stage():
    out = io.StringIO()
    p = Progress(3, stream=out, delay=0.05)
    with p.stage("slow"):
        time.sleep(0.15)
    with p.stage("quick"):
        pass
    p.close()
    assert out.getvalue() == f"1/3 slow {p.timings['slow']:.1f}s\n"
    assert set(p.timings) == {"slow", "quick"} and p.timings["slow"] >= 0.15


def test_terminal_gets_a_redrawn_bar():
    out = _Tty()
    p = Progress(2, stream=out, delay=0.05)
    with p.stage("spectrum"):
        time.sleep(0.4)
    p.close()
    text = out.getvalue()
    assert text.startswith("\r[") and text.endswith("\n")
    assert "1/2 spectrum" in text and "#" * 12 in text  # half the bar after stage 1 of 2


def test_disabled_progress_prints_nothing_but_times():
    out = _Tty()
    p = Progress(1, stream=out, delay=0.0, enabled=False)
    with p.stage("x"):
        time.sleep(0.01)
    p.close()
    assert out.getvalue() == "" and p.timings["x"] > 0
