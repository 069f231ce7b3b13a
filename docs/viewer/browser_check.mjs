// A manual real-browser check of `comic view` (not run by CI): load a page in headless Chromium,
// list every request it makes, fail if one leaves 127.0.0.1 (or, for a file:// page, if any goes to
// the network at all), wait for viser's canvas to draw, and save a screenshot.
//
//   npm install playwright-core   # once, anywhere; Chromium from the system (Debian: apt-get install chromium)
//   node docs/viewer/browser_check.mjs URL OUT.png [SECONDS]
import { chromium } from "playwright-core";
import { mkdtempSync } from "node:fs";
import { tmpdir } from "node:os";
import { join } from "node:path";

const [url, out, seconds = "6"] = process.argv.slice(2);
const profile = mkdtempSync(join(tmpdir(), "comic-view-"));
const browser = await chromium.launchPersistentContext(profile, {
  executablePath: process.env.CHROMIUM ?? "/usr/bin/chromium",
  headless: true,
  viewport: { width: 1100, height: 640 },
  args: ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--no-first-run", "--use-gl=swiftshader",
         "--enable-unsafe-swiftshader"],
});
const page = browser.pages()[0] ?? (await browser.newPage());
const requests = [];
page.on("request", (r) => requests.push(r.url()));
const errors = [];
page.on("pageerror", (e) => errors.push(String(e)));
await page.goto(url);
await page.waitForSelector("canvas", { timeout: 30000 });
await page.waitForTimeout(1000 * Number(seconds));
// close the notice that WebGL runs in software (headless, no GPU), so that it hides nothing
for (const b of await page.locator(".mantine-Notification-closeButton").all()) await b.click().catch(() => {});
await page.waitForTimeout(500);
await page.screenshot({ path: out });
await browser.close();
const local = (u) => /^(data:|blob:|file:|about:)/.test(u) || /^(https?|wss?):\/\/127\.0\.0\.1[:/]/.test(u);
const outside = requests.filter((u) => !local(u));
console.log(JSON.stringify({ url, screenshot: out, requests: requests.length,
  hosts: [...new Set(requests.map((u) => u.split("/").slice(0, 3).join("/")))], outside, errors }));
process.exit(outside.length || errors.length ? 1 : 0);
