// Reads the web exports of `nodrift3r reconstruct` back with third-party tools (run by check_web_exports.sh):
//   node scripts/check_web_exports.mjs OUT_DIR TOOLS_DIR
// scene.glb must pass Khronos' gltf-validator with no error; gaussians.spz and gaussians.splat are converted to
// PLY by PlayCanvas splat-transform (its spz reader is Niantic's library, asked for RDF = our world axes) and
// compared Gaussian by Gaussian with gaussians.ply within each format's quantisation.
import { createRequire } from 'node:module';
import { execFileSync } from 'node:child_process';
import fs from 'node:fs';
import os from 'node:os';
import path from 'node:path';

const [out, tools] = process.argv.slice(2);
if (!out || !tools) throw new Error('usage: check_web_exports.mjs OUT_DIR TOOLS_DIR');
const require = createRequire(path.join(tools, 'package.json'));
const SH_C0 = 0.28209479177387814;
let failed = false;
const fail = (msg) => { console.error(`FAIL ${msg}`); failed = true; };

// --- scene.glb --------------------------------------------------------------------------------------------
const validator = require('gltf-validator');
const glb = path.join(out, 'scene.glb');
const report = await validator.validateBytes(new Uint8Array(fs.readFileSync(glb)), { uri: 'scene.glb', maxIssues: 50 });
const { numErrors, numWarnings, numInfos, messages } = report.issues;
for (const m of messages.filter((m) => m.severity <= 1)) console.error(`  ${m.severity ? 'warning' : 'error'} ${m.code} ${m.pointer ?? ''}: ${m.message}`);
console.log(`scene.glb: gltf-validator ${report.validatorVersion}: ${numErrors} errors, ${numWarnings} warnings, ${numInfos} infos; ` +
    `${report.info?.totalVertexCount} vertices`);
if (numErrors > 0) fail('scene.glb does not validate');

// --- binary little-endian PLY (scalar properties) ----------------------------------------------------------
const TYPES = { char: ['getInt8', 1], int8: ['getInt8', 1], uchar: ['getUint8', 1], uint8: ['getUint8', 1],
    short: ['getInt16', 2], int16: ['getInt16', 2], ushort: ['getUint16', 2], uint16: ['getUint16', 2],
    int: ['getInt32', 4], int32: ['getInt32', 4], uint: ['getUint32', 4], uint32: ['getUint32', 4],
    float: ['getFloat32', 4], float32: ['getFloat32', 4], double: ['getFloat64', 8], float64: ['getFloat64', 8] };

function readPly(file) {
    const buf = fs.readFileSync(file);
    const end = buf.indexOf('end_header\n') + 'end_header\n'.length;
    const lines = buf.subarray(0, end).toString('latin1').split('\n');
    if (!lines.includes('format binary_little_endian 1.0')) throw new Error(`${file}: not binary_little_endian`);
    const elements = [];
    for (const l of lines) {
        const w = l.trim().split(/\s+/);
        if (w[0] === 'element') elements.push({ name: w[1], count: Number(w[2]), props: [] });
        if (w[0] === 'property') {
            if (w[1] === 'list') throw new Error(`${file}: list property ${w[4]} not supported`);
            elements.at(-1).props.push({ name: w[2], type: TYPES[w[1]] });
        }
    }
    const view = new DataView(buf.buffer, buf.byteOffset, buf.byteLength);
    let at = end;
    for (const e of elements) {
        const stride = e.props.reduce((s, p) => s + p.type[1], 0);
        if (e.name === 'vertex') {
            const cols = {};
            let off = 0;
            for (const p of e.props) {
                const col = new Float64Array(e.count);
                for (let i = 0; i < e.count; i++) col[i] = view[p.type[0]](at + i * stride + off, true);
                cols[p.name] = col;
                off += p.type[1];
            }
            return { count: e.count, cols };
        }
        at += stride * e.count;
    }
    throw new Error(`${file}: no vertex element`);
}

// --- splat-transform round trips ---------------------------------------------------------------------------
const tmp = fs.mkdtempSync(path.join(os.tmpdir(), 'nodrift3r-web-'));
const ours = readPly(path.join(out, 'gaussians.ply'));
const nRest = Object.keys(ours.cols).filter((k) => k.startsWith('f_rest_')).length;
const perChannel = nRest / 3;
const sigmoid = (x) => 1 / (1 + Math.exp(-x));
const rgb = (dc) => Math.min(1, Math.max(0, 0.5 + SH_C0 * dc));

function converted(file) {
    const dest = path.join(tmp, `${path.basename(file)}.ply`);
    execFileSync(path.join(tools, 'node_modules/.bin/splat-transform'), ['-q', '-w', file, dest], { stdio: 'inherit' });
    return readPly(dest);
}

/// Largest error of `f(i)` over the Gaussians that `inside(i)` admits, checked against `bound`.
function check(label, n, f, bound, inside = () => true) {
    let worst = 0, used = 0;
    for (let i = 0; i < n; i++) {
        if (!inside(i)) continue;
        used++;
        const e = f(i);
        if (!(e <= worst)) worst = e; // NaN sticks
    }
    const ok = worst <= bound;
    console.log(`  ${ok ? 'ok  ' : 'FAIL'} ${label}: max error ${worst.toExponential(3)} (bound ${bound.toExponential(3)}, ${used} Gaussians)`);
    if (!ok) fail(label);
}

function compare(name, theirs, bounds) {
    const o = ours.cols, t = theirs.cols;
    console.log(`${name} -> splat-transform -> ply: ${theirs.count} Gaussians (gaussians.ply: ${ours.count})`);
    if (theirs.count !== ours.count) return fail(`${name}: ${theirs.count} Gaussians, gaussians.ply has ${ours.count}`);
    const n = ours.count;
    check(`${name} positions`, n, (i) => Math.max(...['x', 'y', 'z'].map((a) => Math.abs(t[a][i] - o[a][i]))), bounds.position);
    check(`${name} colours (rgb)`, n, (i) => Math.max(...[0, 1, 2].map((c) => Math.abs(rgb(t[`f_dc_${c}`][i]) - rgb(o[`f_dc_${c}`][i])))), bounds.colour);
    check(`${name} opacities`, n, (i) => Math.abs(sigmoid(t.opacity[i]) - sigmoid(o.opacity[i])), 0.5 / 255 + 1e-4);
    const inScale = (i) => [0, 1, 2].every((a) => o[`scale_${a}`][i] >= -10 && o[`scale_${a}`][i] <= 5.9);
    check(`${name} ln scales`, n, (i) => Math.max(...[0, 1, 2].map((a) => Math.abs(t[`scale_${a}`][i] - o[`scale_${a}`][i]))), bounds.lnScale, inScale);
    check(`${name} rotations (1 - |q·q'|)`, n, (i) => {
        const q = [0, 1, 2, 3].map((c) => o[`rot_${c}`][i]), p = [0, 1, 2, 3].map((c) => t[`rot_${c}`][i]);
        const norm = (v) => Math.hypot(...v);
        return 1 - Math.abs(q.reduce((s, v, c) => s + v * p[c], 0)) / (norm(q) * norm(p));
    }, bounds.rotation);
    if (!bounds.rest) return;
    const inRange = (i) => [...Array(nRest).keys()].every((j) => Math.abs(o[`f_rest_${j}`][i]) < 0.99);
    for (const [label, bands, bound] of [['band 1', [0, 3], bounds.rest[0]], ['bands 2-3', [3, perChannel], bounds.rest[1]]]) {
        if (bands[1] <= bands[0]) continue;
        check(`${name} SH ${label}`, n, (i) => {
            let e = 0;
            for (let c = 0; c < 3; c++) for (let k = bands[0]; k < bands[1]; k++) {
                const j = c * perChannel + k;
                e = Math.max(e, Math.abs(t[`f_rest_${j}`][i] - o[`f_rest_${j}`][i]));
            }
            return e;
        }, bound, inRange);
    }
}

compare('gaussians.spz', converted(path.join(out, 'gaussians.spz')), {
    position: 0.5 / 4096 + 1e-5, colour: SH_C0 * 0.5 / (0.15 * 255) + 1e-6, lnScale: 1 / 32 + 1e-4, rotation: 5e-4,
    rest: [4.5 / 128 + 1e-6, 8.5 / 128 + 1e-6],
});
compare('gaussians.splat', converted(path.join(out, 'gaussians.splat')), {
    position: 0, colour: 0.5 / 255 + 1e-6, lnScale: 1e-6, rotation: 5e-4,
});
fs.rmSync(tmp, { recursive: true, force: true });
if (failed) process.exit(1);
console.log('web exports: all checks passed');
