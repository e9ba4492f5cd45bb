"""Headless Chromium as the reader of a cavepi report: opens the page (a file:// URL) through
the Chrome DevTools Protocol (Python `websockets` on Chromium's own debugging socket, which
binds 127.0.0.1), waits for its load event, reads the DOM (images and whether each decoded,
the SVG plots, the section headings, the summary and event tables, any external reference,
the resource loads, console errors) and takes a full-page screenshot, which it also measures
with OpenCV (per image: the spread of the screenshot's pixels where the image is drawn).

Usage: chromium_page.py PAGE.html SCREENSHOT.png. Prints one JSON report; exits 1 when
Chromium cannot be started or the protocol fails. Chromium: $CAVEPI_CHROMIUM, else
`chromium`, `chromium-browser` or `google-chrome` on PATH.
"""

import asyncio
import base64
import json
import os
import pathlib
import re
import shutil
import signal
import subprocess
import sys
import tempfile

import cv2
import numpy as np
import websockets

PROBE = r"""(() => {
  const rect = (e) => { const r = e.getBoundingClientRect(); return [r.left + scrollX, r.top + scrollY, r.width, r.height]; };
  const rows = (sel) => [...document.querySelectorAll(sel + ' tr')].slice(1).map(r => [...r.cells].map(c => c.innerText));
  return {
    title: document.title,
    headings: [...document.querySelectorAll('h2')].map(h => h.id),
    images: [...document.images].map(i => ({alt: i.alt, complete: i.complete, width: i.naturalWidth,
      height: i.naturalHeight, data_uri: i.src.startsWith('data:'), rect: rect(i)})),
    svgs: [...document.querySelectorAll('svg')].map(s => ({id: s.id, rect: rect(s),
      paths: s.querySelectorAll('path').length, rects: s.querySelectorAll('rect').length})),
    summary: rows('#summary'),
    events: rows('#event-table'),
    external: [...document.querySelectorAll('[src],[href]')].map(e => e.getAttribute('src') || e.getAttribute('href'))
      .filter(u => !u.startsWith('data:') && !u.startsWith('#')),
    resources: performance.getEntriesByType('resource').map(r => r.name),
    page_height: document.documentElement.scrollHeight,
    page_width: document.documentElement.scrollWidth,
  };
})()"""


def find_chromium():
    for c in [os.environ.get("CAVEPI_CHROMIUM"), "chromium", "chromium-browser", "google-chrome"]:
        if c and shutil.which(c):
            return shutil.which(c)
    raise RuntimeError("no Chromium: install Debian's `chromium` (scripts/test.sh does) or set CAVEPI_CHROMIUM")


class Cdp:
    def __init__(self, ws):
        self.ws, self.next_id, self.events = ws, 0, []

    async def call(self, method, session=None, **params):
        self.next_id += 1
        msg = {"id": self.next_id, "method": method, "params": params}
        if session:
            msg["sessionId"] = session
        await self.ws.send(json.dumps(msg))
        while True:
            m = json.loads(await asyncio.wait_for(self.ws.recv(), timeout=60))
            if m.get("id") == self.next_id:
                if "error" in m:
                    raise RuntimeError(f"{method}: {m['error']}")
                return m["result"]
            self.events.append(m)

    async def wait_event(self, method, session):
        for i, m in enumerate(self.events):
            if m.get("method") == method and m.get("sessionId") == session:
                return self.events.pop(i)
        while True:
            m = json.loads(await asyncio.wait_for(self.ws.recv(), timeout=60))
            if m.get("method") == method and m.get("sessionId") == session:
                return m
            self.events.append(m)


async def probe(ws_url, page, shot):
    async with websockets.connect(ws_url, max_size=None, open_timeout=30) as ws:
        cdp = Cdp(ws)
        target = (await cdp.call("Target.createTarget", url="about:blank"))["targetId"]
        s = (await cdp.call("Target.attachToTarget", targetId=target, flatten=True))["sessionId"]
        await cdp.call("Page.enable", session=s)
        await cdp.call("Runtime.enable", session=s)
        await cdp.call("Log.enable", session=s)
        await cdp.call("Emulation.setDeviceMetricsOverride", session=s, width=1000, height=800, deviceScaleFactor=1, mobile=False)
        await cdp.call("Page.navigate", session=s, url=pathlib.Path(page).resolve().as_uri())
        await cdp.wait_event("Page.loadEventFired", s)
        # the whole page in the viewport (off-screen images may be left unpainted; without a
        # scrollbar the width, and so the layout, may change: measure again until it holds),
        # every image decoded, two frames painted
        h = 800
        for _ in range(4):
            await cdp.call("Runtime.evaluate", session=s, awaitPromise=True, expression=(
                "Promise.all([...document.images].map(i => i.decode())).then(() => new Promise(r =>"
                " requestAnimationFrame(() => requestAnimationFrame(r))))"))
            r = await cdp.call("Runtime.evaluate", session=s, expression=PROBE, returnByValue=True)
            dom = r["result"]["value"]
            if dom["page_height"] == h:
                break
            h = dom["page_height"]
            await cdp.call("Emulation.setDeviceMetricsOverride", session=s, width=1000, height=h, deviceScaleFactor=1, mobile=False)
        else:
            raise RuntimeError(f"the page's height does not settle: {h}")
        w = dom["page_width"]
        png = await cdp.call("Page.captureScreenshot", session=s, format="png",
                             clip={"x": 0, "y": 0, "width": w, "height": h, "scale": 1})
        data = base64.b64decode(png["data"])
        pathlib.Path(shot).write_bytes(data)
        errors = [m["params"] for m in cdp.events if m.get("method") in ("Runtime.exceptionThrown",)
                  or (m.get("method") == "Log.entryAdded" and m["params"]["entry"]["level"] == "error")]
        return dom, data, errors


def main(page, shot):
    exe = find_chromium()
    # Chromium's helper processes may still write into the profile as it goes away
    with tempfile.TemporaryDirectory(ignore_cleanup_errors=True) as profile:
        proc = subprocess.Popen(
            [exe, "--headless", "--no-sandbox", "--disable-gpu", "--remote-debugging-address=127.0.0.1",
             "--remote-debugging-port=0", f"--user-data-dir={profile}", "--no-first-run", "--no-default-browser-check",
             "--disable-background-networking", "--disable-component-update", "--disable-sync", "--disable-extensions",
             "--disable-default-apps", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True)
        try:
            seen = []
            ws_url = None
            for line in proc.stderr:
                seen.append(line)
                m = re.search(r"DevTools listening on (ws://\S+)", line)
                if m:
                    ws_url = m.group(1)
                    break
            if not ws_url:
                raise RuntimeError("Chromium did not open its debugging socket: " + "".join(seen[-20:]))
            version = subprocess.run([exe, "--version"], capture_output=True, text=True).stdout.strip()
            dom, data, errors = asyncio.run(probe(ws_url, page, shot))
        finally:
            os.killpg(proc.pid, signal.SIGKILL)  # the browser and its helpers
            proc.wait()
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise RuntimeError("the screenshot does not decode")
    for i in dom["images"] + dom["svgs"]:
        x, y, w, h = (int(round(v)) for v in i["rect"])
        crop = img[max(y, 0):y + h, max(x, 0):x + w]
        i["drawn_std"] = float(crop.std()) if crop.size else 0.0
    return {"chromium": version, "dom": dom, "console_errors": errors,
            "screenshot": {"width": img.shape[1], "height": img.shape[0], "std": float(img.std()),
                           "non_white_fraction": float((img.min(axis=2) < 250).mean())},
            "problems": []}


if __name__ == "__main__":
    try:
        r = main(sys.argv[1], sys.argv[2])
    except Exception as e:  # the report names the failure
        r = {"problems": [f"{type(e).__name__}: {e}"]}
    print(json.dumps(r))
    sys.exit(1 if r["problems"] else 0)
