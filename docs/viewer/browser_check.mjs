// A manual real-browser check of `comic view` (not run by CI): load a page in headless Chromium,
// list every request it makes, fail if one leaves 127.0.0.1 (or, for a file:// page, if any goes to
// the network at all), wait for viser's canvas to draw (and, for a served viewer, for its control
// panel to fill), optionally move the playback, and save a screenshot. The browser's profile and
// temporary files live in a folder of its own, removed when it is done.
//
//   bash docs/viewer/install_check_tools.sh   # once: Debian's chromium, node, playwright-core
//   node docs/viewer/browser_check.mjs URL OUT.png [SECONDS] [--last-frame | --first-frame]
//
// --last-frame (a served viewer): untick Play and scrub to the track's last frame.
// --first-frame (a saved page): pause at time 0 (the first frame), and fail unless the page shows
// the same scene past its end, where viser's client starts over at time 0.0 (a page showed a late
// frame at 0.0 there before save_recording ended on the first frame).
import { chromium } from "playwright-core";
import { mkdtempSync, rmSync } from "node:fs";
import { tmpdir } from "node:os";
import { join } from "node:path";

const flags = process.argv.slice(2).filter((a) => a.startsWith("--"));
const [url, out, seconds = "6"] = process.argv.slice(2).filter((a) => !a.startsWith("--"));
const profile = mkdtempSync(join(tmpdir(), "comic-view-"));
const requests = [];
const errors = [];
let shown = {};
let taken = false;  // the screenshot, once written
try {
  const browser = await chromium.launchPersistentContext(profile, {
    executablePath: process.env.CHROMIUM ?? "/usr/bin/chromium",
    headless: true,
    viewport: { width: 1100, height: 640 },
    env: { ...process.env, TMPDIR: profile },
    args: ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
           "--disable-component-update", "--disable-sync", "--no-first-run", "--use-gl=swiftshader",
           "--enable-unsafe-swiftshader"],
  });
  try {
    const page = browser.pages()[0] ?? (await browser.newPage());
    page.on("request", (r) => requests.push(r.url()));
    page.on("pageerror", (e) => errors.push(String(e)));
    await page.addInitScript(() => {  // playback's 120 Hz ticks, which --first-frame can hold
      window.__comicTicks = { left: Infinity };
      const every = window.setInterval;
      window.setInterval = (f, ms, ...a) => Math.abs(ms - 1000 / 120) > 1e-6 ? every(f, ms, ...a)
        : every(() => { if (window.__comicTicks.left > 0) { window.__comicTicks.left--; f(); } }, ms);
    });
    await page.goto(url);
    await page.waitForSelector("canvas", { timeout: 60000 });
    if (!url.startsWith("file:")) {  // the panel fills once the server has sent it
      await page.getByText(/frame \d+ of \d+/).first().waitFor({ timeout: 60000 });
    }
    await page.waitForTimeout(1000 * Number(seconds));
    if (flags.includes("--last-frame")) {
      const play = page.getByLabel("Play", { exact: true });
      // events, not clicks: a click waits for the page to settle, which a busy software-drawn page may not
      if (await play.isChecked()) await play.dispatchEvent("click");
      await page.getByRole("slider").first().focus();
      await page.keyboard.press("End");
      await page.waitForTimeout(2000);  // the server poses the body and sends it
    }
    // close the notice that WebGL runs in software (headless, no GPU), so that it hides nothing
    for (const b of await page.locator(".mantine-Notification-closeButton").all()) {
      await b.click().catch(() => {});
    }
    await page.mouse.move(1, 1);  // no tooltip over the scene
    await page.waitForTimeout(500);
    if (flags.includes("--first-frame")) shown = await firstFrame(page);
    if (!url.startsWith("file:")) {
      const panel = await page.getByText(/frame \d+ of \d+/).first().textContent();
      shown = { panel: panel?.match(/frame \d+ of \d+/)?.[0] };
    }
  } catch (e) {
    errors.push(String(e));
  } finally {
    await screenshot(browser);
    await browser.close();
  }
} finally {
  rmSync(profile, { recursive: true, force: true });
}

// A saved page's state as viser's client loops back: a tick that finds it past the end applies
// every update, shows time 0.0 and starts over only at the next tick (8 ms on, or much later in a
// busy browser). Stall the page for longer than the recording, let one tick run, hold the next
// ones, and compare the scene with the page paused at time 0: the same picture (the first frame;
// before save_recording ended on it, the last), else an error. The screenshot is that loop-back.
async function firstFrame(page) {
  const stall = Number(process.env.STALL_SECONDS ?? "12");  // more than the recording lasts
  const scene = async () => {
    await page.waitForTimeout(2000);  // drawn
    const box = await page.locator("canvas").first().boundingBox();
    return page.screenshot({ clip: { ...box, height: box.height - 2 } });
  };
  await page.evaluate((s) => {
    const t = Date.now();
    while (Date.now() - t < 1000 * s);  // the next tick's time step is longer than the recording
    window.__comicTicks.left = 1;
  }, stall);
  const looped = await scene();
  const time = await page.locator("input").first().inputValue();
  await page.screenshot({ path: out });
  taken = true;
  await page.locator("input").first().fill("0");  // paused at time 0
  await page.locator("input").first().evaluate((e) => e.blur());
  const first = await scene();
  const same = first.equals(looped);
  if (!same) errors.push("looping back to time 0.0, the page does not show its first frame");
  return { time, loopBackShowsFirstFrame: same };
}

async function screenshot(browser) {
  const page = browser.pages()[0];
  if (page && !taken) await page.screenshot({ path: out }).catch((e) => errors.push(String(e)));
}

const local = (u) => /^(data:|blob:|file:|about:)/.test(u) || /^(https?|wss?):\/\/127\.0\.0\.1[:/]/.test(u);
const outside = requests.filter((u) => !local(u));
console.log(JSON.stringify({ url, screenshot: out, ...shown, requests: requests.length,
  hosts: [...new Set(requests.map((u) => u.split("/").slice(0, 3).join("/")))], outside, errors }));
process.exit(outside.length || errors.length ? 1 : 0);
