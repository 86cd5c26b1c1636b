// Screenshot one page in headless Chromium with playwright-core (no browser download:
// the system's Chromium is used).  Driven by viz/screenshots.py:
//   node viz/screenshot.cjs URL OUT.png WAITS_MS WIDTH HEIGHT CHROMIUM [AT]
// WAITS_MS is a comma list, e.g. 30000,5000,5000: after each wait the page is
// captured; once two consecutive captures are identical (the page has settled), or
// after the last wait, the whole page is saved to OUT.png.  AT (a fraction 0..1 of
// the recording's time range), if given, moves the viewer's time cursor there once
// the page has settled, by a click on the collapsed time panel's scrubber (its ends,
// TIME_BAR below, are where rerun 0.41 lays them out in a 1600 px wide window), and
// the page is left to settle again.
// playwright-core is resolved from $PLAYWRIGHT_CORE_DIR (its node_modules parent),
// which viz/screenshots.py fills with `npm install playwright-core` once.
"use strict";
const fs = require("fs");
const path = require("path");

// x of the time scrubber's start and end (px) in the bottom row of a 1600 px wide
// viewer with its time panel collapsed (measured on rerun 0.41's web viewer)
const TIME_BAR = [292, 1390];

async function main() {
  const [url, out, waitMs, width, height, chromium, at] = process.argv.slice(2);
  const base = process.env.PLAYWRIGHT_CORE_DIR || ".";
  const { chromium: browserType } = require(path.join(base, "node_modules", "playwright-core"));
  const browser = await browserType.launch({
    executablePath: chromium || "/usr/bin/chromium",
    headless: true,
    args: ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
           "--disable-background-networking", "--ignore-gpu-blocklist"],
  });
  try {
    const page = await browser.newPage({ viewport: { width: Number(width), height: Number(height) } });
    page.on("console", (m) => {
      // the viewer's own failed fetches of internet resources (no network here) are noise
      if (m.type() === "error" && !/fetch|ERR_NAME_NOT_RESOLVED/.test(m.text())) console.error("[page] " + m.text());
    });
    await page.goto(url, { waitUntil: "load", timeout: 120000 });
    const waits = waitMs.split(",").map(Number);
    const shot = { timeout: 180000 };  // a busy software-rendered page takes long to capture
    const clip = { x: 0, y: 40, width: Number(width), height: Number(height) - 40 };
    let waited = 0;
    // capture after each wait until two consecutive captures are identical; compare
    // below the top bar, whose latency readout changes every second
    async function settle(ws, label) {
      let prev = null;
      for (let i = 0; i < ws.length; i++) {
        await page.waitForTimeout(ws[i]);
        waited += ws[i];
        const buf = await page.screenshot({ ...shot, clip });
        const same = prev !== null && prev.equals(buf);
        console.log(`${label}: capture ${i} after ${waited / 1000} s${same ? ": settled" : ""}`);
        if (same) return true;
        prev = buf;
      }
      return false;
    }
    await settle(waits, "load");
    if (at !== undefined) {
      const x0 = TIME_BAR[0] * Number(width) / 1600, x1 = TIME_BAR[1] * Number(width) / 1600;
      await page.mouse.click(x0 + Number(at) * (x1 - x0), Number(height) - 14);
      await page.mouse.move(Number(width) / 2, 20);
      await settle([3000, 3000, 3000, 3000, 3000, 3000, 3000, 3000], "time cursor at " + at);
    }
    fs.writeFileSync(out, await page.screenshot(shot));
  } finally {
    await browser.close();
  }
}

main().catch((e) => {
  console.error(e && e.stack ? e.stack : String(e));
  process.exit(1);
});
