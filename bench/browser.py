"""A report page checked in a real browser: headless Chromium loads a copy of the page with a
small script added, and the script reports what rendered (every heading with a non-empty box,
every table, every image decoded). `python -m bench.browser PAGE.html` prints the result;
the tests run it on the bench and summary reports (tests/test_bench_report.py).

Chromium is Debian's `chromium` package (pipeline/setup.sh installs it where it runs as root).
"""
from __future__ import annotations

import html
import json
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from pipeline.errors import UserError

BROWSERS = ("chromium", "chromium-browser", "google-chrome")
_PROBE = """
<script>
window.addEventListener("load", () => {
  const box = e => { const r = e.getBoundingClientRect(); return r.width > 0 && r.height > 0; };
  const imgs = Array.from(document.images);
  const out = {
    headings: Array.from(document.querySelectorAll("h1, h2, h3")).map(h => [h.textContent.trim(), box(h)]),
    tables: Array.from(document.querySelectorAll("table")).map(t => [t.rows.length, box(t)]),
    wide: Array.from(document.querySelectorAll("table"))
      .filter(t => t.getBoundingClientRect().right > document.documentElement.clientWidth + 1)
      .map(t => t.rows.length ? t.rows[0].textContent.trim().slice(0, 80) : ""),
    cells: Array.from(document.querySelectorAll("td")).map(c => c.textContent.trim()),
    images: imgs.map(i => [i.alt, i.complete && i.naturalWidth > 0 && i.naturalHeight > 0, box(i)]),
  };
  document.body.setAttribute("data-page-check", JSON.stringify(out));
});
</script>
"""


WIDTH = 1280          # the window's width in pixels: no table may be wider


def significant_digits(cell: str) -> int:
    """Significant digits of a table cell that is a number (0 for any other text): 0.9437 -> 4,
    11220 -> 4, 42.41 -> 4, 1e+03 -> 1."""
    m = re.fullmatch(r"[-+−]?(\d+)(?:\.(\d+))?(?:e[-+]?\d+)?", cell.replace(",", ""))
    if not m:
        return 0
    whole, frac = m.group(1).lstrip("0"), m.group(2) or ""
    if whole:
        return len(whole + frac) if frac else len(whole.rstrip("0"))
    return len(frac.lstrip("0"))


class BrowserError(UserError):
    """No browser, or the page could not be loaded; the message says which."""


def browser_path() -> str | None:
    for name in BROWSERS:
        p = shutil.which(name)
        if p:
            return p
    return None


def check_page(page, timeout: float = 120) -> dict:
    """Load `page` in headless Chromium at WIDTH pixels: {"headings": [[text, rendered]],
    "tables": [[rows, rendered]], "images": [[alt, decoded, rendered]], "bytes": size of the
    page, "broken": alts of images that did not decode, "hidden": headings with an empty box,
    "wide": tables wider than the window (their first row), "uncaptioned": images without alt
    text, "long_numbers": table cells showing a number of more than 4 significant digits}."""
    page = Path(page)
    exe = browser_path()
    if exe is None:
        raise BrowserError(f"no Chromium found ({', '.join(BROWSERS)}); make setup installs Debian's "
                           f"chromium when run as root")
    text = page.read_text(encoding="utf-8")
    probed = text.replace("</body>", _PROBE + "</body>") if "</body>" in text else text + _PROBE
    with tempfile.TemporaryDirectory(prefix="page-check-") as tmp:
        copy = Path(tmp) / page.name
        copy.write_text(probed, encoding="utf-8")
        for rel in re.findall(r'(?:src|href)="([^":#]+\.(?:png|jpg|csv|html))"', text):
            src = page.parent / rel       # linked files next to the page, where there are any
            if src.is_file():
                (Path(tmp) / rel).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy(src, Path(tmp) / rel)
        cmd = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
               f"--window-size={WIDTH},1024",
               "--allow-file-access-from-files", f"--user-data-dir={tmp}/profile",
               "--virtual-time-budget=15000", "--dump-dom", copy.as_uri()]
        try:
            r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
        except subprocess.TimeoutExpired:
            raise BrowserError(f"{page}: Chromium did not finish loading in {timeout:.0f} s") from None
    m = re.search(r'data-page-check="([^"]*)"', r.stdout)
    if r.returncode != 0 or not m:
        raise BrowserError(f"{page}: Chromium gave no result (exit {r.returncode}): {r.stderr.strip()[-400:]}")
    out = json.loads(html.unescape(m.group(1)))
    out["bytes"] = page.stat().st_size
    out["broken"] = [alt for alt, ok, _ in out["images"] if not ok]
    out["hidden"] = [t for t, shown in out["headings"] if not shown]
    out["uncaptioned"] = [i for i, (alt, _, _) in enumerate(out["images"]) if not alt.strip()]
    out["long_numbers"] = [c for c in out.pop("cells") if significant_digits(c) > 4]
    return out


def main(argv=None) -> int:
    from pipeline.stage import cli_main

    def body(argv) -> int:
        import argparse
        ap = argparse.ArgumentParser(prog="python -m bench.browser", description=__doc__)
        ap.add_argument("page", nargs="+")
        args = ap.parse_args(argv)
        bad = 0
        for p in args.page:
            res = check_page(p)
            ok = not res["broken"] and not res["hidden"]
            bad += not ok
            print(f"{p}: {res['bytes'] / 1024:.0f} KB, {len(res['headings'])} headings, {len(res['tables'])} tables, "
                  f"{len(res['images'])} images; broken images {res['broken'] or 'none'}; headings not rendered "
                  f"{res['hidden'] or 'none'}")
        return 1 if bad else 0

    return cli_main("bench.browser", body, argv)


if __name__ == "__main__":
    sys.exit(main())
