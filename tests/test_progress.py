"""The terminal's progress bars (outputs/progress.py, tqdm) as a log file receives them."""

import io

from drake_gnc.outputs.progress import CampaignProgress, ProgressBar


def test_a_flights_bar_in_a_log_file_is_a_few_lines_ending_at_the_flight_time():
    """A log file (not a terminal) gets the bar's first and last states, not one a second:
    116 callbacks in well under LOG_INTERVAL_S give two records, the last at 100 % with the
    flight's time and the real-time factor t / wall, then a newline."""
    out = io.StringIO()
    bar = ProgressBar(out)
    for t in range(1, 117):
        bar(float(t), 116.0, t / 20.0)  # 20 times real time
    bar.close()  # as the command does when the flight is over
    text = out.getvalue()
    records = [r for r in text.split("\r") if r.strip()]
    assert len(records) == 2 and text.endswith("\n")
    assert "100%" in records[-1] and "t 116.0/116.0 s, RTF  20.0" in records[-1]


def test_a_resumed_campaigns_bar_counts_the_runs_on_disk():
    """One of three runs was on disk: the bar starts there and ends at 3/3 with the failures
    of all runs."""
    out = io.StringIO()
    bar = CampaignProgress(3, out)
    bar(2, 0, 1, 2)
    bar(3, 1, 2, 2)
    last = [r for r in out.getvalue().split("\r") if r.strip()][-1]
    assert "runs 3/3, failed 1" in last and "100%" in last


def test_a_flight_past_its_planned_end_stays_at_its_total():
    """A flight that runs past t_end (a hold at the end) is drawn at 100 %, not as a bar
    whose total tqdm has dropped; a flight whose end moves (a detour) is drawn to it."""
    for calls, last in (
        ([(100.0, 116.0, 5.0), (120.0, 116.0, 6.0)], "t 116.0/116.0 s, RTF  20.0"),
        ([(100.0, 116.0, 5.0), (118.0, 130.0, 5.9), (130.0, 130.0, 6.5)], "t 130.0/130.0 s"),
    ):
        out = io.StringIO()
        bar = ProgressBar(out)
        for call in calls:
            bar(*call)
        bar.close()
        assert last in out.getvalue().split("\r")[-1]
