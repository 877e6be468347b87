"""Open every page of the built documentation in headless Chromium; fail on a page that does not render or an image
that does not load.

    python3 docs/check_pages.py [--html docs/_build/html] [--timeout 180] [--chromium chromium]

The built site is served on 127.0.0.1 (Python's ``http.server``, in a thread). One Chromium run (``--headless
--dump-dom --virtual-time-budget``) opens a generated checker page that loads each page in an iframe, four at a time,
and tests that the page answers 200, has a title, a heading and text in its main part, that its stylesheets loaded,
and that every ``<img>`` is ``complete`` with ``naturalWidth > 0``. Every other host resolves to nothing, so a page
that needs the network shows here as it would offline. Relative links are also checked (in Python): each must name a
file of the build. The exit status is 1 with one line per failure (page, and the image or link), 2 when the check
itself cannot run (no build, no Chromium, Chromium did not finish in time).
"""

from __future__ import annotations

import argparse
import functools
import html
import http.server
import json
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import urllib.parse
from html.parser import HTMLParser
from pathlib import Path

DOCS = Path(__file__).resolve().parent
CHECKER = "/__check_pages__.html"
RESULT_ID = "sb3-bisim-check-result"
# pages with no main text of their own: the search page fills itself from a query
NO_MAIN_TEXT = {"search.html"}

CHECKER_PAGE = """<!DOCTYPE html>
<html><head><meta charset="utf-8"><title>page check</title></head>
<body>
<pre id="%(result_id)s">running</pre>
<script>
const PAGES = %(pages)s;
const NO_MAIN_TEXT = %(no_main_text)s;
const PARALLEL = 4;
const PAGE_TIMEOUT_MS = 20000;
const failures = [];
let checked = 0, images = 0;

function problemsOf(page, doc) {
  const problems = [];
  if (!doc || !doc.body) return ["no document"];
  if (!doc.title.trim()) problems.push("no <title>");
  const main = doc.querySelector("[role=main]") || doc.body;
  if (!NO_MAIN_TEXT.includes(page)) {
    if (!main.querySelector("h1")) problems.push("no <h1> in the main part");
    if (main.innerText.trim().length < 20) problems.push("the main part is (nearly) empty");
  }
  for (const link of doc.querySelectorAll("link[rel=stylesheet]")) {
    if (!link.sheet) problems.push("stylesheet did not load: " + link.getAttribute("href"));
  }
  for (const img of doc.querySelectorAll("img")) {
    images += 1;
    if (!(img.complete && img.naturalWidth > 0)) problems.push("image did not load: " + img.getAttribute("src"));
  }
  return problems;
}

function checkPage(page) {
  return new Promise(async (resolve) => {
    let response;
    try {
      response = await fetch(page, {cache: "no-store"});
    } catch (error) {
      failures.push([page, "fetch failed: " + error]);
      return resolve();
    }
    if (response.status !== 200) {
      failures.push([page, "HTTP " + response.status]);
      return resolve();
    }
    const frame = document.createElement("iframe");
    let done = false;
    const finish = (problems) => {
      if (done) return;
      done = true;
      for (const problem of problems) failures.push([page, problem]);
      checked += 1;
      frame.remove();
      resolve();
    };
    const timer = setTimeout(() => finish(["did not finish loading in " + PAGE_TIMEOUT_MS / 1000 + " s"]), PAGE_TIMEOUT_MS);
    frame.addEventListener("load", () => {
      const doc = frame.contentDocument;
      // lazy images in an iframe off screen would wait for ever: load them now, then look
      const lazy = doc ? [...doc.querySelectorAll("img[loading=lazy]")] : [];
      lazy.forEach((img) => { img.loading = "eager"; });
      Promise.all(lazy.map((img) => img.complete ? null : new Promise((r) => { img.onload = img.onerror = r; })))
        .then(() => { clearTimeout(timer); finish(problemsOf(page, doc)); });
    });
    frame.style.width = "1280px";
    frame.style.height = "800px";
    frame.src = page;
    document.body.appendChild(frame);
  });
}

async function main() {
  const queue = [...PAGES];
  const worker = async () => { while (queue.length) await checkPage(queue.shift()); };
  await Promise.all(Array.from({length: PARALLEL}, worker));
  document.getElementById("%(result_id)s").textContent =
    JSON.stringify({done: true, checked: checked, images: images, failures: failures});
}
main();
</script>
</body></html>
"""


class LinkParser(HTMLParser):
    """The ``href`` of every ``<a>`` and the ``src`` of every ``<img>`` of a page."""

    def __init__(self) -> None:
        super().__init__()
        self.links: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        wanted = {"a": "href", "img": "src"}.get(tag)
        for name, value in attrs:
            if name == wanted and value:
                self.links.append(value)


def broken_links(root: Path, pages: list[str]) -> list[tuple[str, str]]:
    """(page, link) for each relative link or image source that names no file of the build."""
    broken = []
    for page in pages:
        parser = LinkParser()
        parser.feed((root / page).read_text(encoding="utf-8"))
        for link in parser.links:
            parts = urllib.parse.urlsplit(link)
            if parts.scheme or parts.netloc or not parts.path:
                continue  # another site (not checked: no network here), or a fragment of this page
            target = (root / page).parent / urllib.parse.unquote(parts.path)
            if target.is_dir():
                target = target / "index.html"
            if not target.resolve().is_file():
                broken.append((page, f"link to a missing file: {link}"))
    return broken


class Handler(http.server.SimpleHTTPRequestHandler):
    checker_page = b""

    def do_GET(self) -> None:
        if self.path == CHECKER:
            self.send_response(200)
            self.send_header("Content-Type", "text/html; charset=utf-8")
            self.send_header("Content-Length", str(len(self.checker_page)))
            self.end_headers()
            self.wfile.write(self.checker_page)
        else:
            super().do_GET()

    def log_message(self, format: str, *args: object) -> None:
        pass


def find_chromium(name: str | None) -> str | None:
    for candidate in ([name] if name else ["chromium", "chromium-browser", "google-chrome"]):
        path = shutil.which(candidate)
        if path:
            return path
    return None


def run_chromium(chromium: str, url: str, timeout: float) -> str:
    with tempfile.TemporaryDirectory(prefix="check-pages-") as profile:
        command = [chromium, "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                   "--no-first-run", "--disable-extensions", f"--user-data-dir={profile}",
                   # every host but this one resolves to nothing: no page may need the network
                   "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1",
                   f"--virtual-time-budget={int(timeout * 1000)}", "--dump-dom", url]
        result = subprocess.run(command, capture_output=True, text=True, timeout=timeout + 30)
    return result.stdout


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--html", type=Path, default=DOCS / "_build" / "html", help="the built site (make docs)")
    parser.add_argument("--timeout", type=float, default=180.0, help="seconds for the whole browser check")
    parser.add_argument("--chromium", default=None, help="the browser (default: chromium on PATH)")
    args = parser.parse_args(argv)
    start = time.monotonic()

    root = args.html.resolve()
    pages = sorted(str(p.relative_to(root)) for p in root.rglob("*.html")
                   if not any(part in ("_static", "_sources", "_images") for part in p.relative_to(root).parts))
    if "index.html" not in pages:
        print(f"check_pages: no built site at {root} (run make docs first)", file=sys.stderr)
        return 2
    chromium = find_chromium(args.chromium)
    if chromium is None:
        print("check_pages: no chromium on PATH (Debian: apt-get install chromium)", file=sys.stderr)
        return 2

    failures = broken_links(root, pages)
    Handler.checker_page = (CHECKER_PAGE % {"pages": json.dumps(pages), "no_main_text": json.dumps(sorted(NO_MAIN_TEXT)),
                                            "result_id": RESULT_ID}).encode()
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(Handler, directory=str(root)))
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        dom = run_chromium(chromium, f"http://127.0.0.1:{server.server_address[1]}{CHECKER}", args.timeout)
    except subprocess.TimeoutExpired:
        print(f"check_pages: chromium did not finish in {args.timeout + 30:.0f} s", file=sys.stderr)
        return 2
    finally:
        server.shutdown()
        server.server_close()

    marker = f'<pre id="{RESULT_ID}">'
    result = None
    if marker in dom:
        text = html.unescape(dom.split(marker, 1)[1].split("</pre>", 1)[0])
        try:
            result = json.loads(text)
        except ValueError:
            result = None
    if not result or not result.get("done"):
        print(f"check_pages: the browser check did not finish within its budget of {args.timeout:.0f} s "
              "(virtual time); rerun with a larger --timeout", file=sys.stderr)
        return 2
    failures += [tuple(failure) for failure in result["failures"]]
    failures = list(dict.fromkeys(failures))  # an image inside a link is one failure, not two
    if result["checked"] != len(pages):
        failures.append(("(all)", f"{result['checked']} of {len(pages)} pages checked"))
    for page, problem in failures:
        print(f"FAIL {page}: {problem}")
    print(f"check_pages: {len(pages)} pages, {result['images']} images, {len(failures)} failure(s), "
          f"{time.monotonic() - start:.1f} s")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
