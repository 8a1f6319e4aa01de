from tasks.sweep.report import markdown_report, write_plots


def _summary():
    per_decile = [None] + [{"count": 3, "ar": d / 10, "ar_vsd": 0.1, "ar_mssd": 0.2, "ar_mspd": 0.3} for d in range(1, 10)]
    pick = {"success_rate": 0.5, "per_decile": [None] + [{"count": 3, "success_rate": 0.5}] * 9}
    return {
        "methods": {
            "waldo": {"uar": 0.5, "ar": 0.6, "ar_vsd": 0.5, "ar_mssd": 0.6, "ar_mspd": 0.7, "per_decile": per_decile,
                      "pick": pick, "latency_s": {"median": 0.4, "p90": 0.5}},
        },
        "oracle_pick": {"success_rate": 0.9, "per_decile": [None] + [{"count": 3, "success_rate": 0.9}] * 9},
    }


def test_markdown_has_every_decile_and_the_oracle():
    text = markdown_report(_summary())
    assert "| waldo | 0.500 | 0.600 |" in text
    assert "90-100%" in text and "oracle (GT pose)" in text
    assert "| *instances* | | | 0 | 3 |" in text


def test_plots_are_written(tmp_path):
    paths = write_plots(_summary(), tmp_path)
    assert {p.name for p in paths} == {"recall_per_decile.png", "pick_per_decile.png", "ar_vs_uar.png"}
    assert all(p.stat().st_size > 1000 for p in paths)
