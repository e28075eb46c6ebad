// Opens the Rerun web viewer a live irmap session serves, in headless chromium,
// waits for the recording to stream in from the session's gRPC server, and
// takes screenshots until told to stop.
//
//   node watch.mjs VIEWER_URL GRPC_PORT OUT_PREFIX [min_bytes] [first_s] [interval_s] [timeout_s]
//
// Once min_bytes have come from the gRPC port, writes OUT_PREFIX-1.png after
// first_s, then OUT_PREFIX-2.png, ... one every interval_s, and prints one JSON line per
// screenshot: what the page has received from that port so far (requests,
// HTTP statuses, bytes) and the screenshot's path. It stops when a line arrives
// on its standard input (the caller has seen what it wanted) or after timeout_s,
// then prints a last JSON line with "done": true and the page's console errors.
// Exit code 0 when the data came, 1 when it did not, 2 on a usage error.
import { chromium } from 'playwright-core';

const [url, grpcPort, outPrefix, minBytesArg, firstArg, intervalArg, timeoutArg] = process.argv.slice(2);
if (!url || !grpcPort || !outPrefix) {
  console.error('usage: node watch.mjs VIEWER_URL GRPC_PORT OUT_PREFIX [min_bytes] [first_s] [interval_s] [timeout_s]');
  process.exit(2);
}
const minBytes = Number(minBytesArg ?? 100000);
const firstMs = 1000 * Number(firstArg ?? 10);
const intervalMs = 1000 * Number(intervalArg ?? 3);
const deadline = Date.now() + 1000 * Number(timeoutArg ?? 60);
// VIEWPORT=WxH: the page size (software rendering costs grow with it)
const viewport = (process.env.VIEWPORT ?? '1280x800').split('x').map(Number);
const sleep = (ms) => new Promise((resolve) => setTimeout(resolve, ms));
let told = false;
process.stdin.on('data', () => { told = true; });
process.stdin.on('end', () => { told = true; });

// Software WebGL (SwiftShader through ANGLE): there is no GPU here.
const browser = await chromium.launch({
  executablePath: process.env.CHROMIUM ?? '/usr/bin/chromium',
  headless: true,
  args: ['--no-sandbox', '--disable-background-networking', '--use-gl=angle', '--use-angle=swiftshader',
         '--enable-unsafe-swiftshader'],
});
const grpc = { requests: 0, statuses: [], bytes: 0 };
const consoleErrors = [];
const start = Date.now();
const seconds = () => (Date.now() - start) / 1000;
let shots = 0;
let screenshotTimeouts = 0;
try {
  const page = await browser.newPage({ viewport: { width: viewport[0], height: viewport[1] }, deviceScaleFactor: 1 });
  page.on('console', (msg) => { if (msg.type() === 'error') consoleErrors.push(msg.text().slice(0, 300)); });
  page.on('response', (response) => {
    if (new URL(response.url()).port === String(grpcPort)) grpc.statuses.push(response.status());
  });
  // The viewer reads the gRPC stream with fetch; the bytes of a body that never
  // ends are only seen at the protocol level.
  const cdp = await page.context().newCDPSession(page);
  const grpcRequests = new Set();
  cdp.on('Network.requestWillBeSent', (event) => {
    if (new URL(event.request.url).port === String(grpcPort)) {
      grpcRequests.add(event.requestId);
      grpc.requests += 1;
    }
  });
  cdp.on('Network.dataReceived', (event) => {
    if (grpcRequests.has(event.requestId)) grpc.bytes += event.dataLength;
  });
  await cdp.send('Network.enable');
  await page.goto(url, { waitUntil: 'load' });
  while (grpc.bytes < minBytes && Date.now() < deadline) await sleep(250);
  while (grpc.bytes >= minBytes && !told && Date.now() < deadline) {
    await sleep(shots ? intervalMs : firstMs); // a screenshot costs seconds of software rendering
    const path = `${outPrefix}-${shots + 1}.png`;
    try {
      await page.screenshot({ path, timeout: 60000 }); // software rendering on a busy machine is slow
    } catch (err) {
      // a frame that took too long to render (a busy machine): try again until the deadline
      if (err.name !== 'TimeoutError') throw err;
      screenshotTimeouts += 1;
      continue;
    }
    shots += 1;
    console.log(JSON.stringify({ path, at_s: seconds(), grpc }));
  }
} finally {
  await browser.close();
}
console.log(JSON.stringify({ done: true, at_s: seconds(), shots, screenshot_timeouts: screenshotTimeouts, grpc,
                             console_errors: consoleErrors }));
process.exit(grpc.bytes >= minBytes ? 0 : 1);
