"""``gcs-service campaign FILE --out DIR --screen``: screen every run, run the chosen subset
live (resumable, as any campaign), and write the screened report."""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

from gcs_service.campaigns.runner import (
    INVOCATIONS,
    RESULTS,
    _read_jsonl,
    note_invocation,
    prepare,
    run_campaign,
)
from gcs_service.campaigns.screen import (
    SCREEN,
    agreement,
    live_runs,
    screen_campaign,
    screen_settings,
    select_live,
    write_screened,
)
from gcs_service.campaigns.screen_report import write_screen_report
from gcs_service.campaigns.spec import Campaign


def screened_command(args: argparse.Namespace, campaign: Campaign, console: Any) -> int:
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
    )

    settings = screen_settings(campaign)
    out = Path(args.out)
    prepare(campaign, out).close()          # refuses a DIR holding another campaign
    n_runs = sum(1 for run in campaign.runs() if not run.has_link)
    console.print(f"campaign '{campaign.name}': {len(campaign.scenarios)} scenarios, "
                  f"{n_runs} runs to screen")
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), console=console) as bar:
        task = bar.add_task("screening (batch engine)", total=n_runs)
        screened = screen_campaign(campaign, settings,
                                   progress=lambda n: bar.advance(task, n))
    write_screened(out / SCREEN, screened.records)
    selection = select_live(campaign, screened, settings)
    ids = live_runs(campaign, selection)
    console.print(f"screened {len(screened.records)} runs in {screened.wall_s:.1f} s; "
                  f"{len(selection.scenarios)} scenarios ({len(ids)} runs) to run live",
                  highlight=False)
    before = sum(1 for r in _read_jsonl(out / RESULTS) if r.get("run") in ids)
    t0 = time.monotonic()
    records = run_campaign(campaign, out, args.jobs, console, args.limit, args.cpus,
                           select=ids, engine=args.engine, address=args.address,
                           run_cpus=args.run_cpus)
    live = {rid: r for rid, r in records.items() if rid in ids}
    note_invocation(out, args, len(live) - before, time.monotonic() - t0)
    rows = agreement(screened.records, live, settings)
    engine = "" if args.engine == "local" else f" --engine {args.engine}"
    command = (f"gcs-service campaign {campaign.source} --out {out} --screen "
               f"--jobs {args.jobs}{engine}")
    report = write_screen_report(campaign, screened, selection, live, rows, settings, out,
                                 console, command=command,
                                 invocations=_read_jsonl(out / INVOCATIONS))
    console.print(f"wrote {report}, {out / SCREEN} and {out / RESULTS}")
    return 1 if any(r["status"] != "ok" for r in live.values()) else 0
