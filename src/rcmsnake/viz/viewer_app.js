// rcmsnake viewer page: decode the embedded scene, link three.js from blob URLs, draw, play.
// World frame = the arm's D-H base frame, z up, metres.

const check = document.getElementById("selfcheck");

function fail(why) {
  check.textContent = "fail: " + why;
  check.dataset.state = "fail";
}

// ------------------------------------------------------------------ payload
async function gunzip(bytes) {
  const stream = new Blob([bytes]).stream().pipeThrough(new DecompressionStream("gzip"));
  return new Uint8Array(await new Response(stream).arrayBuffer());
}

function base64Bytes(text) {
  const bin = atob(text.replace(/\s+/g, ""));
  const out = new Uint8Array(bin.length);
  for (let i = 0; i < bin.length; i++) out[i] = bin.charCodeAt(i);
  return out;
}

const TYPES = { f32: Float32Array, u32: Uint32Array, u16: Uint16Array, i8: Int8Array, u8: Uint8Array };

// One block: "RCMV", u32 header length, JSON header, binary part (8-byte aligned offsets).
function readBlocks(bytes) {
  const blocks = [];
  let at = 0;
  const text = new TextDecoder();
  while (at < bytes.length) {
    const magic = text.decode(bytes.subarray(at, at + 4));
    if (magic !== "RCMV") throw new Error("corrupt payload block at byte " + at);
    const hlen = new DataView(bytes.buffer, bytes.byteOffset + at + 4, 4).getUint32(0, true);
    const head = JSON.parse(text.decode(bytes.subarray(at + 8, at + 8 + hlen)));
    const start = at + 8 + hlen;
    const arrays = {};
    for (const [name, a] of Object.entries(head.arrays)) {
      const off = start + a.offset;
      if (a.dtype === "utf8") {
        arrays[name] = text.decode(bytes.subarray(off, off + a.bytes));
      } else {
        const T = TYPES[a.dtype];
        const copy = bytes.slice(off, off + a.bytes); // aligned copy
        arrays[name] = new T(copy.buffer, 0, a.bytes / T.BYTES_PER_ELEMENT);
        arrays[name].shape = a.shape;
      }
    }
    blocks.push({ meta: head.meta, arrays });
    at = start + head.size;
  }
  return blocks;
}

function moduleUrl(text) {
  return URL.createObjectURL(new Blob([text], { type: "text/javascript" }));
}

async function linkThree(js) {
  const coreUrl = moduleUrl(js.core);
  const moduleText = js.module.split(CORE_IMPORT).join("from '" + coreUrl + "'");
  const threeUrl = moduleUrl(moduleText);
  const orbitUrl = moduleUrl(js.orbit.split(THREE_IMPORT).join("from '" + threeUrl + "'"));
  const THREE = await import(threeUrl);
  const { OrbitControls } = await import(orbitUrl);
  return { THREE, OrbitControls };
}

// ------------------------------------------------------------------ helpers
function fmt(x, digits) {
  if (!Number.isFinite(x)) return "–";
  if (x !== 0 && Math.abs(x) < Math.pow(10, -digits)) return x.toExponential(2);
  return x.toFixed(digits);
}

function fmtSig(x) {
  if (!Number.isFinite(x)) return "–";
  if (x === 0) return "0";
  const a = Math.abs(x);
  if (a >= 0.01 && a < 1e4) return x.toPrecision(4).replace(/\.?0+$/, "");
  return x.toExponential(3);
}

function upperBound(arr, x) { // first index with arr[i] > x
  let lo = 0, hi = arr.length;
  while (lo < hi) { const mid = (lo + hi) >> 1; if (arr[mid] <= x) lo = mid + 1; else hi = mid; }
  return lo;
}

async function main() {
  const blocks = readBlocks(await gunzip(base64Bytes(document.getElementById("payload").textContent)));
  if (blocks.length < 2) throw new Error("payload lacks the three.js block");
  const scene = blocks[0], js = blocks[1].arrays;
  const meta = scene.meta, A = scene.arrays;
  const { THREE, OrbitControls } = await linkThree(js);
  const V = (x, y, z) => new THREE.Vector3(x, y, z);

  // ---------------------------------------------------------------- renderer
  const stage = document.getElementById("stage");
  let renderer;
  try {
    renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
  } catch (err) {
    fail("WebGL unavailable (" + (err && err.message ? err.message : err) + ")");
    return;
  }
  renderer.setPixelRatio(window.devicePixelRatio || 1);
  renderer.setSize(window.innerWidth, window.innerHeight);
  stage.appendChild(renderer.domElement);
  const world = new THREE.Scene();
  const background = new THREE.Color(0xeef1f4);
  world.background = background;
  const camera = new THREE.PerspectiveCamera(35, window.innerWidth / window.innerHeight, 0.001, 50);
  camera.up.set(0, 0, 1);
  const controls = new OrbitControls(camera, renderer.domElement);
  controls.enableDamping = false;
  world.add(new THREE.HemisphereLight(0xffffff, 0x9096a0, 1.5));
  const key = new THREE.DirectionalLight(0xffffff, 2.0);
  const fill = new THREE.DirectionalLight(0xffffff, 0.8);
  camera.add(key); camera.add(fill); // lights follow the eye: every view is lit
  key.position.set(0.5, 1.0, 0.3); fill.position.set(-1.0, -0.3, 0.2);
  world.add(camera);

  const layers = {}; // name -> {objects, label, color, on}
  function layer(name, label, color, objects, on = true) {
    layers[name] = { label, color, objects, on };
    for (const o of objects) { o.visible = on; world.add(o); }
  }
  const std = (color, extra = {}) => new THREE.MeshStandardMaterial(
    Object.assign({ color: new THREE.Color(color), roughness: 0.55, metalness: 0.15 }, extra));
  const idOf = new Map(); // mesh -> id colour class for the self-check ("arm", "sdm", "unit")

  // ---------------------------------------------------------------- arm
  const nFrames = meta.frames;
  const dh = A.frame_dh, sdmPts = A.frame_sdm, readout = A.frame_read, status = A.frame_status;
  const frameMatrix = (f, i) => {
    const o = (f * 7 + i) * 12, m = new THREE.Matrix4();
    m.set(dh[o], dh[o + 1], dh[o + 2], dh[o + 3], dh[o + 4], dh[o + 5], dh[o + 6], dh[o + 7],
      dh[o + 8], dh[o + 9], dh[o + 10], dh[o + 11], 0, 0, 0, 1);
    return m;
  };
  const offsets = meta.link_offsets.map((r) => new THREE.Matrix4().set(
    r[0], r[1], r[2], r[3], r[4], r[5], r[6], r[7], r[8], r[9], r[10], r[11], 0, 0, 0, 1));
  const linkGroups = [];
  const armObjects = [];
  if (meta.links.length === 7) {
    for (let i = 0; i < 7; i++) {
      const g = new THREE.Group();
      g.matrixAutoUpdate = false;
      for (const part of meta.links[i]) {
        const q = A[part.positions.array], n = q.length / 3;
        const pos = new Float32Array(q.length);
        const lo = part.positions.lo, span = part.positions.span;
        for (let v = 0; v < n; v++)
          for (let c = 0; c < 3; c++) pos[3 * v + c] = lo[c] + (q[3 * v + c] / 65535) * span[c];
        const geo = new THREE.BufferGeometry();
        geo.setAttribute("position", new THREE.BufferAttribute(pos, 3));
        geo.setAttribute("normal", new THREE.BufferAttribute(A[part.normals], 3, true));
        geo.setIndex(new THREE.BufferAttribute(A[part.indices], 1));
        const c = new THREE.Color().setRGB(part.color[0], part.color[1], part.color[2], THREE.SRGBColorSpace);
        const mesh = new THREE.Mesh(geo, std(c, { roughness: 0.45, metalness: 0.25 }));
        idOf.set(mesh, "arm");
        g.add(mesh);
      }
      linkGroups.push(g);
      armObjects.push(g);
    }
  } else { // schematic links between consecutive D-H origins
    for (let i = 0; i < 7; i++) {
      const g = new THREE.Group();
      g.matrixAutoUpdate = false;
      linkGroups.push(g);
    }
    const matLink = std(0x8fa3b5), matJoint = std(0x3b4048);
    const unit = new THREE.CylinderGeometry(1, 1, 1, 24);
    unit.translate(0, 0.5, 0);
    const schematic = new THREE.Group();
    schematic.userData.bars = [];
    for (let i = 0; i < 6; i++) {
      const bar = new THREE.Mesh(unit, matLink);
      bar.matrixAutoUpdate = false;
      const joint = new THREE.Mesh(new THREE.CylinderGeometry(0.045, 0.045, 0.11, 24), matJoint);
      joint.rotation.x = Math.PI / 2;
      linkGroups[i].add(joint);
      idOf.set(bar, "arm"); idOf.set(joint, "arm");
      schematic.add(bar);
      schematic.userData.bars.push(bar);
    }
    armObjects.push(schematic, ...linkGroups);
  }
  layer("arm", meta.links.length === 7 ? meta.arm + " (" + meta.mesh_source.split(",")[0] + " meshes)"
    : meta.arm + ": " + meta.mesh_source, "#5a7a8c", armObjects);

  // ---------------------------------------------------------------- actuation unit
  const unitGroup = new THREE.Group();
  unitGroup.matrixAutoUpdate = false;
  const L = meta.tool_length;
  const housingLen = Math.min(0.09, 0.3 * L), shaftR = 0.003;
  const housing = new THREE.Mesh(new THREE.CylinderGeometry(0.032, 0.032, housingLen, 32), std(0xc9ced6));
  housing.rotation.x = Math.PI / 2; housing.position.z = housingLen / 2;
  const shaft = new THREE.Mesh(new THREE.CylinderGeometry(shaftR, shaftR, L - housingLen, 20),
    std(0xaab2bc, { metalness: 0.3, roughness: 0.35 }));
  shaft.rotation.x = Math.PI / 2; shaft.position.z = housingLen + (L - housingLen) / 2;
  unitGroup.add(housing, shaft);
  idOf.set(housing, "unit"); idOf.set(shaft, "unit");
  layer("unit", "actuation unit (schematic housing + " + (L * 1000).toFixed(0) + " mm rigid shaft)",
    "#9aa3ad", [unitGroup]);

  // ---------------------------------------------------------------- tubes (SDM, paths)
  const RADIAL = 12;
  function tubeGeometry(count) {
    const geo = new THREE.BufferGeometry();
    geo.setAttribute("position", new THREE.BufferAttribute(new Float32Array(count * RADIAL * 3), 3));
    geo.setAttribute("normal", new THREE.BufferAttribute(new Float32Array(count * RADIAL * 3), 3));
    const idx = [];
    for (let s = 0; s + 1 < count; s++)
      for (let r = 0; r < RADIAL; r++) {
        const a = s * RADIAL + r, b = s * RADIAL + ((r + 1) % RADIAL);
        const c = a + RADIAL, d = b + RADIAL;
        idx.push(a, c, b, b, c, d);
      }
    geo.setIndex(count * RADIAL > 65535 ? new THREE.Uint32BufferAttribute(idx, 1) : new THREE.Uint16BufferAttribute(idx, 1));
    return geo;
  }
  // Fill a tube around a polyline (parallel-transported frames).
  function fillTube(geo, pts, count, radius) {
    const pos = geo.attributes.position.array, nrm = geo.attributes.normal.array;
    const p = (k) => V(pts[3 * k], pts[3 * k + 1], pts[3 * k + 2]);
    let tangent = V(0, 0, 1), normal = null;
    for (let k = 0; k < count; k++) {
      const a = p(Math.max(0, k - 1)), b = p(Math.min(count - 1, k + 1));
      const t = b.sub(a);
      if (t.lengthSq() > 1e-24) tangent = t.normalize();
      if (normal === null) {
        normal = Math.abs(tangent.z) < 0.9 ? V(0, 0, 1) : V(1, 0, 0);
        normal.sub(tangent.clone().multiplyScalar(normal.dot(tangent))).normalize();
      } else {
        normal.sub(tangent.clone().multiplyScalar(normal.dot(tangent)));
        if (normal.lengthSq() < 1e-12) normal = Math.abs(tangent.z) < 0.9 ? V(0, 0, 1) : V(1, 0, 0);
        normal.sub(tangent.clone().multiplyScalar(normal.dot(tangent))).normalize();
      }
      const binormal = tangent.clone().cross(normal);
      const c = p(k);
      for (let r = 0; r < RADIAL; r++) {
        const ang = (2 * Math.PI * r) / RADIAL;
        const nx = Math.cos(ang) * normal.x + Math.sin(ang) * binormal.x;
        const ny = Math.cos(ang) * normal.y + Math.sin(ang) * binormal.y;
        const nz = Math.cos(ang) * normal.z + Math.sin(ang) * binormal.z;
        const o = 3 * (k * RADIAL + r);
        pos[o] = c.x + radius * nx; pos[o + 1] = c.y + radius * ny; pos[o + 2] = c.z + radius * nz;
        nrm[o] = nx; nrm[o + 1] = ny; nrm[o + 2] = nz;
      }
    }
    geo.attributes.position.needsUpdate = true;
    geo.attributes.normal.needsUpdate = true;
    geo.computeBoundingSphere();
  }

  const S = sdmPts.length / (nFrames * 3);
  const sdmGeo = tubeGeometry(S);
  const sdmMesh = new THREE.Mesh(sdmGeo, std(0xff7f0e, { roughness: 0.4 }));
  const tipBall = new THREE.Mesh(new THREE.SphereGeometry(0.0032, 20, 12), std(0xd45500));
  idOf.set(sdmMesh, "sdm"); idOf.set(tipBall, "sdm");
  layer("sdm", "SDM (constant-curvature arc through the logged tip)", "#ff7f0e", [sdmMesh, tipBall]);

  // ---------------------------------------------------------------- holes
  const holeObjects = [];
  const segOfHole = new Map(); // hole index -> its first segment (a sweep through several holes)
  meta.segments.forEach((g, k) => { if (!segOfHole.has(g.hole_index)) segOfHole.set(g.hole_index, k); });
  const holeColour = (k) => meta.segments.length > 1 && segOfHole.has(k)
    ? new THREE.Color(["#1a9641", "#2b83ba", "#e08214", "#35978f", "#8c510a", "#c51b7d"][segOfHole.get(k) % 6])
    : new THREE.Color(k === 0 ? 0x17becf : 0x8c8c8c);
  const yAxis = V(0, 1, 0), zAxis = V(0, 0, 1);
  meta.holes.forEach((h, k) => {
    const axis = V(...h.axis).normalize(), rcm = V(...h.rcm);
    const g = new THREE.Group();
    g.position.copy(rcm);
    const cyl = new THREE.Mesh(new THREE.CylinderGeometry(h.radius, h.radius, 0.05, 48, 1, true),
      new THREE.MeshStandardMaterial({ color: holeColour(k), transparent: true,
        opacity: 0.22, side: THREE.DoubleSide, depthWrite: false }));
    cyl.quaternion.setFromUnitVectors(yAxis, axis);
    const ring = new THREE.Mesh(new THREE.RingGeometry(h.radius, h.radius + 0.006, 64),
      std(0x4a4f57, { side: THREE.DoubleSide, metalness: 0.5 }));
    ring.quaternion.setFromUnitVectors(zAxis, axis);
    const dot = new THREE.Mesh(new THREE.SphereGeometry(0.0009, 12, 8), std(0x111111));
    const axisLine = new THREE.Line(new THREE.BufferGeometry().setFromPoints(
      [axis.clone().multiplyScalar(-0.06), axis.clone().multiplyScalar(0.06)]),
      new THREE.LineDashedMaterial({ color: 0x222222, dashSize: 0.004, gapSize: 0.002 }));
    axisLine.computeLineDistances();
    g.add(cyl, ring, dot, axisLine);
    holeObjects.push(g);
  });
  const eps = meta.holes.length ? meta.holes[0].radius * 1000 : NaN;
  const radii = [...new Set(meta.holes.map((h) => fmtSig(h.radius * 1000)))].join(", ");
  layer("holes", (meta.holes.length > 1 ? meta.holes.length + " screw holes and their ε cylinders (ε = " + radii +
    (meta.segments.length > 1 ? " mm; the holes used in their segment's colour, the others grey)"
      : " mm; the scenario's hole in cyan, the others grey)") : "screw hole and ε cylinder (ε = " + radii + " mm)") +
    ", RCM point",
    "#17becf", holeObjects);

  // ---------------------------------------------------------------- paths
  // Segments (a sweep's holes, in order) and parts (components) share the figure's colours.
  const SEG_COLOURS = ["#1a9641", "#2b83ba", "#e08214", "#35978f", "#8c510a", "#c51b7d"];
  const PART_COLOURS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#9467bd", "#8c564b", "#e377c2", "#bcbd22", "#17becf"];
  const TRANSIT_COLOUR = "#8a8f96";
  const segs = meta.segments, nSeg = segs.length, multi = nSeg > 1;
  const segColour = (k) => SEG_COLOURS[k % SEG_COLOURS.length];
  const partColour = (k) => PART_COLOURS[k % PART_COLOURS.length]; // k: 0-based part
  // Runs of equal values in a per-point segment array: [segment, first, end) each.
  function runs(seg, n) {
    const out = [];
    for (let i = 0; i < n;) { let j = i; while (j < n && seg[j] === seg[i]) j++; out.push([seg[i], i, j]); i = j; }
    return out;
  }
  const path = A.path, nPath = path.length / 3;
  const pathObjects = [];
  for (const [k, a, b] of runs(A.path_seg, nPath)) { // one polyline a hole: withdrawn between them
    const pts = path.subarray(3 * a, 3 * b), count = b - a;
    const colour = multi ? segColour(k) : "#1f77b4";
    const geo = tubeGeometry(count);
    fillTube(geo, pts, count, 0.0005);
    pathObjects.push(new THREE.Mesh(geo, new THREE.MeshStandardMaterial({ color: colour,
      transparent: true, opacity: 0.5, depthWrite: false })));
    pathObjects.push(new THREE.Line(new THREE.BufferGeometry().setAttribute("position",
      new THREE.BufferAttribute(pts, 3)), new THREE.LineBasicMaterial({ color: colour })));
  }
  layer("path", "desired path (" + meta.path_source + (multi ? "; one per segment, in its colour" : "") + ")",
    multi ? segColour(0) : "#1f77b4", pathObjects);
  // The achieved tip: one trace a segment, each point in its segment's colour (red for a
  // run of one segment), transit points (cutter off) grey.
  const traceT = A.trace_t, trace = A.trace_tip, nTrace = traceT.length;
  const traceParts = []; // {a, b, tube, line}: trace points a..b-1
  const traceObjects = [];
  const tmpC = new THREE.Color();
  for (const [k, a, b] of runs(A.trace_seg, nTrace)) {
    const pts = trace.subarray(3 * a, 3 * b), count = b - a;
    const geo = tubeGeometry(count);
    fillTube(geo, pts, count, 0.00022);
    const cols = new Float32Array(count * RADIAL * 3), lineCols = new Float32Array(count * 3);
    const base = new THREE.Color(multi ? segColour(k) : "#d62728"), grey = new THREE.Color(TRANSIT_COLOUR);
    for (let i = 0; i < count; i++) {
      tmpC.copy(A.trace_cut[a + i] ? base : grey);
      for (let r = 0; r < RADIAL; r++) tmpC.toArray(cols, 3 * (i * RADIAL + r));
      tmpC.toArray(lineCols, 3 * i);
    }
    geo.setAttribute("color", new THREE.BufferAttribute(cols, 3));
    const tube = new THREE.Mesh(geo, std(0xffffff, { vertexColors: true }));
    const lineGeo = new THREE.BufferGeometry().setAttribute("position", new THREE.BufferAttribute(pts, 3));
    lineGeo.setAttribute("color", new THREE.BufferAttribute(lineCols, 3));
    const line = new THREE.Line(lineGeo, new THREE.LineBasicMaterial({ vertexColors: true }));
    traceParts.push({ a, b, tube, line });
    traceObjects.push(tube, line);
  }
  layer("trace", "achieved tip trace (up to now" + (meta.phases ? "; transits, cutter off, grey" : "") + ")",
    multi ? segColour(0) : "#d62728", traceObjects);

  // ---------------------------------------------------------------- lesion (sweeps)
  let removedMesh = null, removedTimes = null, removedSeg = null, lesionBox = null;
  if (meta.lesion) {
    const les = meta.lesion, a = les.affine_mm;
    const toWorld = new THREE.Matrix4().set(a[0], a[1], a[2], a[3], a[4], a[5], a[6], a[7],
      a[8], a[9], a[10], a[11], 0, 0, 0, 1).premultiply(new THREE.Matrix4().makeScale(0.001, 0.001, 0.001));
    const corner = toWorld.clone().multiply(new THREE.Matrix4().makeTranslation(-0.5, -0.5, -0.5));
    const surface = (part, color, opacity) => {
      const c = A[part.corners];
      const geo = new THREE.BufferGeometry();
      geo.setAttribute("position", new THREE.BufferAttribute(Float32Array.from(c), 3));
      geo.setIndex(new THREE.BufferAttribute(A[part.indices], 1));
      geo.computeVertexNormals();
      const mesh = new THREE.Mesh(geo, new THREE.MeshStandardMaterial({ color, transparent: true, opacity,
        depthWrite: false, side: THREE.DoubleSide }));
      mesh.matrixAutoUpdate = false;
      mesh.matrix.copy(corner);
      return mesh;
    };
    const lesionMesh = surface(les.lesion, 0xe3b23c, 0.28);
    lesionMesh.geometry.computeBoundingBox();
    lesionBox = lesionMesh.geometry.boundingBox.clone().applyMatrix4(corner);
    layer("lesion", "lesion (" + les.voxels + " voxels, translucent)", "#e3b23c", [lesionMesh]);
    if (les.unreachable.voxels > 0)
      layer("unreachable", "unreachable part (" + les.unreachable.voxels + " voxels)", "#8e24aa",
        [surface(les.unreachable, 0x8e24aa, 0.55)]);
    if (les.removed.count > 0) {
      const ijk = A[les.removed.voxels];
      removedTimes = A[les.removed.times];
      removedSeg = A[les.removed.segment];
      removedMesh = new THREE.InstancedMesh(new THREE.BoxGeometry(1, 1, 1), std(0xffffff), les.removed.count);
      const m = new THREE.Matrix4(), colours = SEG_COLOURS.map((c) => new THREE.Color(c));
      for (let i = 0; i < les.removed.count; i++) {
        m.makeTranslation(ijk[3 * i], ijk[3 * i + 1], ijk[3 * i + 2]);
        removedMesh.setMatrixAt(i, m);
        removedMesh.setColorAt(i, colours[removedSeg[i] % colours.length]);
      }
      removedMesh.instanceMatrix.needsUpdate = true;
      removedMesh.instanceColor.needsUpdate = true;
      removedMesh.computeBoundingSphere();
      const holder = new THREE.Group();
      holder.matrixAutoUpdate = false;
      holder.matrix.copy(toWorld);
      holder.add(removedMesh);
      const cleared = meta.bone && meta.bone.body_in === "cleared";
      layer("removed", (cleared ? "cleared cavity (where the body may go)" : "removed volume") +
        " (grows with time" + (multi ? "; each voxel in the colour of the segment that cut it" : "") + ")",
        segColour(0), [holder]);
    }
    if (les.parts_left.length) {
      const objects = les.parts_left.map((p) => surface(p, new THREE.Color(partColour(p.part - 1)), 0.6));
      layer("left", "what was left, by part (" + les.parts_left.map((p) => "part " + p.part + ": " +
        p.voxels + " voxels").join(", ") + ")", partColour(les.parts_left[0].part - 1), objects, false);
    }
  }

  // ---------------------------------------------------------------- bone and body clearance (collisions on)
  if (meta.bone) {
    const geo = new THREE.BufferGeometry();
    geo.setAttribute("position", new THREE.BufferAttribute(A[meta.bone.positions], 3));
    geo.setIndex(new THREE.BufferAttribute(A[meta.bone.indices], 1));
    geo.computeVertexNormals();
    const boneMesh = new THREE.Mesh(geo, new THREE.MeshStandardMaterial({ color: 0xb89f74, transparent: true,
      opacity: 0.22, depthWrite: false, side: THREE.DoubleSide, roughness: 0.8, metalness: 0.0 }));
    boneMesh.renderOrder = 2; // after the opaque tool: the tool shows through the bone
    const hs = meta.bone.holes.map((h) => h.hole_index);
    layer("bone", "bone and cup around bore, channel and lesion (boundary of the free space of hole" +
      (hs.length > 1 ? "s " : " ") + hs.join(", ") + ", " + fmtSig(meta.bone.cell_mm) + " mm cells, translucent" +
      (meta.bone.body_in === "cleared" ? "; the body may pass only where the cutter has cleared" : "") + ")",
      "#b89f74", [boneMesh]);
  }
  // Clearance colours: 0 mm (touching bone) red, through yellow, to green at scale_mm and beyond.
  const RAMP = [[0.0, new THREE.Color(0xd7301f)], [0.5, new THREE.Color(0xfee08b)], [1.0, new THREE.Color(0x1a9850)]];
  function clearanceColour(mm, scale, out) {
    const u = Math.max(0, Math.min(1, mm / scale));
    const k = u <= RAMP[1][0] ? 0 : 1;
    const w = (u - RAMP[k][0]) / (RAMP[k + 1][0] - RAMP[k][0]);
    return out.copy(RAMP[k][1]).lerp(RAMP[k + 1][1], w);
  }
  let bodyFrame = null;
  if (meta.body) {
    const B = meta.body, pts = A[B.points], clr = A[B.clearance_mm], parts = A[B.parts], offs = A[B.offsets];
    const n = B.max_samples;
    const pos = new Float32Array(3 * n), col = new Float32Array(3 * n);
    const geo = new THREE.BufferGeometry();
    geo.setAttribute("position", new THREE.BufferAttribute(pos, 3));
    geo.setAttribute("color", new THREE.BufferAttribute(col, 3));
    const dots = new THREE.Points(geo, new THREE.PointsMaterial({ size: 0.0016, vertexColors: true,
      sizeAttenuation: true, depthTest: false }));
    const lineGeo = new THREE.BufferGeometry();
    lineGeo.setAttribute("position", geo.getAttribute("position"));
    lineGeo.setAttribute("color", geo.getAttribute("color"));
    const line = new THREE.Line(lineGeo, new THREE.LineBasicMaterial({ vertexColors: true, depthTest: false }));
    dots.renderOrder = line.renderOrder = 3; // drawn over the tool: the samples sit on its axis
    dots.frustumCulled = line.frustumCulled = false;
    layer("body", "shaft and SDM body samples (body.csv), coloured by clearance to bone", "#fee08b", [line, dots]);
    const c = new THREE.Color();
    bodyFrame = (f) => {
      const a = offs[f], b = offs[f + 1];
      let least = Infinity, backbone = 0;
      for (let i = a; i < b; i++) {
        const j = i - a;
        pos[3 * j] = pts[3 * i]; pos[3 * j + 1] = pts[3 * i + 1]; pos[3 * j + 2] = pts[3 * i + 2];
        clearanceColour(clr[i], B.scale_mm, c);
        col[3 * j] = c.r; col[3 * j + 1] = c.g; col[3 * j + 2] = c.b;
        least = Math.min(least, clr[i]);
        if (parts[i] < 2) backbone = j + 1; // the rim (part 2) is not on the backbone line
      }
      geo.attributes.position.needsUpdate = true; geo.attributes.color.needsUpdate = true;
      geo.setDrawRange(0, b - a); lineGeo.setDrawRange(0, backbone);
      return least;
    };
  }

  // ---------------------------------------------------------------- floor
  const grid = new THREE.GridHelper(2, 20, 0xb5bcc5, 0xd3d8de);
  grid.rotation.x = Math.PI / 2;
  const axes = new THREE.AxesHelper(0.15);
  layer("grid", "floor grid (0.1 m), base axes x/y/z = red/green/blue", "#b5bcc5", [grid, axes]);

  // ---------------------------------------------------------------- legend & details
  const legend = document.getElementById("legend");
  for (const [name, l] of Object.entries(layers)) {
    const row = document.createElement("label");
    const box = document.createElement("input");
    box.type = "checkbox"; box.checked = l.on; box.dataset.layer = name;
    box.addEventListener("change", () => { l.on = box.checked; for (const o of l.objects) o.visible = l.on; draw(); });
    const sw = document.createElement("span"); sw.className = "sw"; sw.style.background = l.color;
    const text = document.createElement("span"); text.textContent = l.label;
    row.append(box, sw, text);
    legend.append(row);
  }
  if (meta.body) { // the clearance colour bar, under the layers
    const bar = document.createElement("div");
    bar.id = "clearance-bar";
    const stops = RAMP.map(([u, c]) => "#" + c.getHexString() + " " + (100 * u) + "%").join(", ");
    bar.innerHTML = '<div class="cb-title">clearance to bone [mm]</div><div class="cb-ramp"></div>' +
      '<div class="cb-ticks"><span>0</span><span>' + fmtSig(meta.body.scale_mm / 2) + '</span><span>≥ ' +
      fmtSig(meta.body.scale_mm) + '</span></div>';
    bar.querySelector(".cb-ramp").style.background = "linear-gradient(to right, " + stops + ")";
    legend.append(bar);
    const readoutBox = document.getElementById("readout");
    const label = document.createElement("span"); label.textContent = "clearance";
    const value = document.createElement("b"); value.id = "r-clearance"; value.textContent = "–";
    readoutBox.append(label, value);
  }
  // The sweep's segments and parts, in the info card; the readout gains the frame's segment
  // and the volume removed up to now (per segment).
  const readoutEl = document.getElementById("readout");
  const addReadout = (name, id) => {
    const label = document.createElement("span"); label.textContent = name;
    const value = document.createElement("b"); value.id = id; value.textContent = "–";
    readoutEl.append(label, value);
    return value;
  };
  const segRow = meta.phases || multi ? addReadout("segment", "r-segment") : null;
  const shownBySegment = new Array(nSeg).fill(0);
  const removedRow = removedMesh ? addReadout("removed", "r-removed") : null;
  if (meta.phases || multi || meta.parts.length) {
    const box = document.getElementById("sweep");
    const row = (colour, text, cls) => {
      const d = document.createElement("div"); d.className = "sw-row" + (cls ? " " + cls : "");
      const sw = document.createElement("span"); sw.className = "sw"; sw.style.background = colour;
      const tx = document.createElement("span"); tx.textContent = text;
      d.append(sw, tx); box.append(d);
    };
    const head = (text) => { const h = document.createElement("div"); h.className = "sw-head"; h.textContent = text; box.append(h); };
    head("segments (holes, in order)");
    segs.forEach((g, k) => row(segColour(k), "segment " + (k + 1) + ": hole " + g.hole_index + ", " +
      (g.achieved_ml !== undefined ? fmtSig(g.achieved_ml) + " mL removed, " : "") + g.ticks + " ticks" +
      (g.transit_ticks ? " (" + g.transit_ticks + " transit)" : "") + ", t " + g.t_start_s.toFixed(2) + "–" +
      g.t_end_s.toFixed(2) + " s", "seg"));
    if (meta.parts.length) {
      head("parts (components)");
      // with collisions on, the part's collision-free cuttable volume (the figure's label), not the tip-only one
      meta.parts.forEach((p, k) => row(partColour(k), "part " + (k + 1) + ": " + (p.collision_free_cuttable_ml != null
        ? fmtSig(p.achieved_ml) + " mL removed, " + fmtSig(p.collision_free_cuttable_ml) + " mL collision-free cuttable ("
        : fmtSig(p.achieved_ml) + " of " + fmtSig(p.cuttable_ml) + " mL cuttable removed (") + fmtSig(p.volume_ml) + " mL)" +
        (p.reason ? " — left: " + p.reason : p.hole_index !== null ? ", hole " + p.hole_index : ""),
        p.reason ? "left" : "part"));
    }
    box.style.display = "block";
  }
  const details = document.getElementById("details");
  const addDetail = (text) => { const d = document.createElement("div"); d.textContent = text; details.append(d); };
  addDetail(meta.sdm_label + ".");
  addDetail("Rebuilt with rcmsnake's " + meta.arm + " kinematics; model tip vs logged tip: max " +
    fmtSig(meta.model_tip_gap_mm) + " mm.");
  addDetail(nFrames + " frames of " + meta.ticks + " ticks, " + fmtSig(meta.duration_s) + " s.");
  if (meta.summary.length) addDetail("run: " + meta.summary.map(([k, v]) => k + " " + (typeof v === "number" ? fmtSig(v) : v)).join(", "));
  if (meta.body) addDetail("body.csv: least logged clearance " + fmtSig(meta.body.min_clearance_mm) + " mm (all ticks).");
  if (meta.bone && meta.bone.note) addDetail(meta.bone.note);
  if (meta.bone_note) addDetail(meta.bone_note);
  if (meta.coverage) addDetail("coverage: " + meta.coverage.map(([k, v]) => k + " " + (typeof v === "number" ? fmtSig(v) : v)).join(", "));

  // ---------------------------------------------------------------- frames
  const readT = (f) => readout[4 * f];
  let frame = 0;
  const scratch = new THREE.Matrix4();
  function applyFrame(f) {
    frame = Math.max(0, Math.min(nFrames - 1, f | 0));
    for (let i = 0; i < 7; i++) {
      const g = linkGroups[i];
      g.matrix.copy(frameMatrix(frame, i));
      if (meta.links.length === 7) g.matrix.multiply(offsets[i]);
      g.matrixWorldNeedsUpdate = true;
    }
    const schematic = armObjects.find((o) => o.userData && o.userData.bars);
    if (schematic) { // bars from D-H origin i to i+1
      for (let i = 0; i < 6; i++) {
        const a = V().setFromMatrixPosition(frameMatrix(frame, i)), b = V().setFromMatrixPosition(frameMatrix(frame, i + 1));
        const d = b.clone().sub(a), len = d.length(), bar = schematic.userData.bars[i];
        const q = new THREE.Quaternion().setFromUnitVectors(yAxis, len > 1e-9 ? d.clone().normalize() : yAxis);
        bar.matrix.compose(a, q, V(0.03, Math.max(len, 1e-6), 0.03));
        bar.matrixWorldNeedsUpdate = true;
      }
    }
    unitGroup.matrix.copy(frameMatrix(frame, 6));
    unitGroup.matrixWorldNeedsUpdate = true;
    const pts = sdmPts.subarray(frame * S * 3, (frame + 1) * S * 3);
    fillTube(sdmGeo, pts, S, 0.003);
    tipBall.position.set(pts[3 * S - 3], pts[3 * S - 2], pts[3 * S - 1]);
    const t = readT(frame);
    const upto = Math.max(1, upperBound(traceT, t));
    for (const p of traceParts) {
      const n = Math.max(0, Math.min(upto, p.b) - p.a);
      p.tube.geometry.setDrawRange(0, Math.max(0, n - 1) * RADIAL * 6);
      p.line.geometry.setDrawRange(0, n);
    }
    if (removedMesh) {
      removedMesh.count = upperBound(removedTimes, t);
      shownBySegment.fill(0);
      for (let i = 0; i < removedMesh.count; i++) shownBySegment[removedSeg[i]]++;
    }
    if (segRow) {
      const k = A.frame_seg[frame];
      segRow.textContent = (k + 1) + " of " + nSeg + " · hole " + segs[k].hole_index + " · " +
        (A.frame_cut[frame] ? "cutting" : "transit, cutter off");
      segRow.style.color = segColour(k);
    }
    if (removedRow) {
      const ml = meta.lesion.voxel_ml;
      removedRow.textContent = fmtSig(removedMesh.count * ml) + " mL" + (multi ? " (" +
        shownBySegment.map((c, k) => "seg " + (k + 1) + " " + fmtSig(c * ml)).join(", ") + ")" : "");
    }
    if (bodyFrame) document.getElementById("r-clearance").textContent = "min " + fmtSig(bodyFrame(frame)) + " mm";

    document.getElementById("r-t").textContent = fmt(t, 3) + " s";
    document.getElementById("r-cable").textContent = fmt(readout[4 * frame + 1], 3) + " mm";
    document.getElementById("r-err").textContent = fmtSig(readout[4 * frame + 2]) + " mm";
    document.getElementById("r-rcm").textContent = fmtSig(readout[4 * frame + 3]) + " mm" +
      (Number.isFinite(eps) ? " (ε " + fmtSig(eps) + ")" : "");
    document.getElementById("r-status").textContent = meta.status_names[status[frame]] || "?";
    document.getElementById("r-frame").textContent = (frame + 1) + " / " + nFrames;
    slider.value = String(frame);
  }

  // ---------------------------------------------------------------- views
  // Each view is a camera pose fitted to its points; the other view is drawn as an inset.
  function fit(cam, points, dir, pad, aspect) {
    const box = new THREE.Box3().setFromPoints(points);
    const centre = box.getCenter(V()), radius = Math.max(box.getSize(V()).length() / 2, 0.01) * pad;
    const fov = THREE.MathUtils.degToRad(cam.fov);
    const fitH = radius / Math.sin(fov / 2), fitW = radius / Math.sin(Math.atan(Math.tan(fov / 2) * aspect));
    const dist = Math.max(fitH, fitW);
    cam.up.set(0, 0, 1);
    cam.position.copy(centre).add(dir.clone().normalize().multiplyScalar(dist));
    cam.near = Math.max(dist / 1000, 0.0005); cam.far = dist * 20;
    cam.lookAt(centre);
    cam.updateProjectionMatrix();
    return centre;
  }
  function holeSide(axis) {
    let ref = V(1, 0, 0);
    if (Math.abs(axis.dot(ref)) > Math.cos(THREE.MathUtils.degToRad(10))) ref = V(0, 1, 0);
    const e1 = ref.sub(axis.clone().multiplyScalar(ref.dot(axis))).normalize();
    const e2 = axis.clone().cross(e1);
    return e1.add(e2).normalize();
  }
  function placeView(cam, name, aspect = cam.aspect) {
    const h = meta.holes[segs[A.frame_seg[frame]].hole_index] || meta.holes[0]; // the frame's segment's hole
    const rcm = h ? V(...h.rcm) : V(0, 0, 0), axis = h ? V(...h.axis).normalize() : V(0, 0, -1);
    if (name === "arm") {
      const pts = [V(0, 0, 0), rcm];
      for (let i = 0; i < 7; i++) pts.push(V().setFromMatrixPosition(frameMatrix(frame, i)));
      const tip = sdmPts.subarray((frame + 1) * S * 3 - 3, (frame + 1) * S * 3);
      pts.push(V(tip[0], tip[1], tip[2]));
      const az = Math.atan2(rcm.y, rcm.x) - THREE.MathUtils.degToRad(70), el = THREE.MathUtils.degToRad(20);
      return fit(cam, pts, V(Math.cos(el) * Math.cos(az), Math.cos(el) * Math.sin(az), Math.sin(el)), 1.12, aspect);
    }
    const pts = [rcm];
    for (let k = 0; k < nPath; k++) pts.push(V(path[3 * k], path[3 * k + 1], path[3 * k + 2]));
    const now = sdmPts.subarray(frame * S * 3, (frame + 1) * S * 3);
    for (let k = 0; k < S; k++) pts.push(V(now[3 * k], now[3 * k + 1], now[3 * k + 2]));
    if (lesionBox && !lesionBox.isEmpty()) pts.push(lesionBox.min.clone(), lesionBox.max.clone());
    const a55 = THREE.MathUtils.degToRad(55);
    const eye = axis.clone().multiplyScalar(-Math.cos(a55)).add(holeSide(axis).multiplyScalar(Math.sin(a55)));
    return fit(cam, pts, eye, 1.25, aspect);
  }
  const insetCam = new THREE.PerspectiveCamera(35, 1, 0.001, 50);
  const insetBox = document.getElementById("inset");
  const insetOn = document.getElementById("inset-on");
  function insetRect() { // pixels, canvas coordinates with y up
    const W = window.innerWidth, H = window.innerHeight;
    const w = Math.round(Math.min(0.38 * W, 600)), h = Math.round(Math.min(0.44 * H, 420));
    return { x: W - w - 8, y: 74, w, h };
  }
  let view = "arm";
  function setView(name) {
    view = name === "rcm" ? "rcm" : "arm";
    const r = insetRect(), W = window.innerWidth, H = window.innerHeight;
    // With the inset on, fit the main view into the part of the window left of it.
    const free = insetOn.checked ? Math.max(W - r.w - 16, W / 2) : W;
    camera.aspect = W / H;
    if (free < W) camera.setViewOffset(W, H, (W - free) / 2, 0, W, H);
    else camera.clearViewOffset();
    controls.target.copy(placeView(camera, view, free / H));
    controls.update();
    insetCam.aspect = r.w / r.h;
    placeView(insetCam, view === "arm" ? "rcm" : "arm");
    Object.assign(insetBox.style, { width: r.w + "px", height: r.h + "px", right: "8px", bottom: r.y + "px" });
    insetBox.querySelector("span").textContent = view === "arm" ? "RCM zoom" : "whole arm";
    document.getElementById("view-arm").classList.toggle("on", view === "arm");
    document.getElementById("view-rcm").classList.toggle("on", view === "rcm");
  }

  // ---------------------------------------------------------------- id pass (self-check, ids=1)
  const ID_COLOURS = { arm: new THREE.Color(1, 0, 0), sdm: new THREE.Color(0, 1, 0), unit: new THREE.Color(0, 0, 1) };
  const idMaterials = {};
  for (const [k, c] of Object.entries(ID_COLOURS)) idMaterials[k] = new THREE.MeshBasicMaterial({ color: c });
  function withIds(fn) {
    const saved = [];
    world.traverse((o) => {
      if (o.isLight || o === world || o.isCamera) return;
      const cls = idOf.get(o);
      if (cls) { saved.push([o, "material", o.material]); o.material = idMaterials[cls]; }
      else if (o.isMesh || o.isLine || o.isLineSegments || o.isPoints) { saved.push([o, "visible", o.visible]); o.visible = false; }
    });
    const bg = world.background;
    world.background = new THREE.Color(0, 0, 0);
    const saveOut = renderer.outputColorSpace, saveTone = renderer.toneMapping;
    renderer.outputColorSpace = THREE.LinearSRGBColorSpace; renderer.toneMapping = THREE.NoToneMapping;
    try { return fn(); } finally {
      for (const [o, k, v] of saved) o[k] = v;
      world.background = bg;
      renderer.outputColorSpace = saveOut; renderer.toneMapping = saveTone;
    }
  }
  function countIds(cam) {
    const size = renderer.getDrawingBufferSize(new THREE.Vector2());
    const w = Math.max(1, Math.floor(size.x)), h = Math.max(1, Math.floor(size.y));
    const target = new THREE.WebGLRenderTarget(w, h);
    const px = new Uint8Array(w * h * 4);
    const saveAspect = cam.aspect;
    cam.aspect = w / h; cam.updateProjectionMatrix();
    withIds(() => {
      renderer.setRenderTarget(target);
      renderer.render(world, cam);
      renderer.readRenderTargetPixels(target, 0, 0, w, h, px);
      renderer.setRenderTarget(null);
    });
    target.dispose();
    cam.aspect = saveAspect; cam.updateProjectionMatrix();
    const counts = { arm: 0, sdm: 0, unit: 0 };
    for (let i = 0; i < px.length; i += 4) {
      const r = px[i], g = px[i + 1], b = px[i + 2];
      if (r > 200 && g < 40 && b < 40) counts.arm++;
      else if (g > 200 && r < 40 && b < 40) counts.sdm++;
      else if (b > 200 && r < 40 && g < 40) counts.unit++;
    }
    return counts;
  }

  let idsMode = false;
  function render(cam) {
    if (idsMode) withIds(() => renderer.render(world, cam));
    else renderer.render(world, cam);
  }
  function draw() {
    const W = window.innerWidth, H = window.innerHeight;
    renderer.setScissorTest(false);
    renderer.setViewport(0, 0, W, H);
    render(camera);
    insetBox.style.display = insetOn.checked ? "block" : "none";
    if (insetOn.checked) {
      const r = insetRect();
      renderer.setScissorTest(true);
      renderer.setViewport(r.x, r.y, r.w, r.h);
      renderer.setScissor(r.x, r.y, r.w, r.h);
      render(insetCam);
      renderer.setScissorTest(false);
      renderer.setViewport(0, 0, W, H);
    }
  }

  // ---------------------------------------------------------------- controls
  const slider = document.getElementById("slider");
  slider.max = String(nFrames - 1);
  if (multi || meta.phases) { // the time line under the slider: each frame's segment colour, transits grey
    const stops = [];
    let from = 0;
    const colourAt = (f) => A.frame_cut[f] ? segColour(A.frame_seg[f]) : TRANSIT_COLOUR;
    for (let f = 1; f <= nFrames; f++) {
      if (f < nFrames && colourAt(f) === colourAt(from)) continue;
      const a = (100 * from / nFrames).toFixed(3), b = (100 * f / nFrames).toFixed(3);
      stops.push(colourAt(from) + " " + a + "%", colourAt(from) + " " + b + "%");
      from = f;
    }
    const bar = document.getElementById("segbar");
    bar.style.background = "linear-gradient(to right, " + stops.join(", ") + ")";
    bar.style.display = "block";
    bar.dataset.runs = String(stops.length / 2);
  }
  const playBtn = document.getElementById("play");
  const speedSel = document.getElementById("speed");
  let playing = false, simTime = 0, lastNow = null, started = false;
  let looping = false; // the animation loop runs only while playing: an idle page does nothing
  function setPlaying(on) {
    playing = on && nFrames > 1;
    if (playing && frame >= nFrames - 1) { applyFrame(0); }
    simTime = readT(frame);
    lastNow = null;
    playBtn.textContent = playing ? "❚❚ pause" : "▶ play";
    playBtn.classList.toggle("on", playing);
    if (playing && !looping && started) { looping = true; requestAnimationFrame(tick); }
  }
  function writeHash() {
    const p = new URLSearchParams({ view, frame: String(frame) });
    if (speedSel.value !== "1") p.set("speed", speedSel.value);
    if (!insetOn.checked) p.set("inset", "0");
    if (idsMode) p.set("ids", "1");
    history.replaceState(null, "", "#" + p.toString());
  }
  function readHash() {
    const p = new URLSearchParams(location.hash.slice(1));
    idsMode = p.get("ids") === "1";
    insetOn.checked = p.get("inset") !== "0";
    if (p.has("speed")) {
      const s = p.get("speed");
      if ([...speedSel.options].some((o) => o.value === s)) speedSel.value = s;
    }
    const f = parseInt(p.get("frame") || "0", 10);
    applyFrame(Number.isFinite(f) ? f : 0);
    setView(p.get("view") || "arm");
    setPlaying(p.get("play") === "1");
  }
  playBtn.addEventListener("click", () => { setPlaying(!playing); writeHash(); });
  slider.addEventListener("input", () => { setPlaying(false); applyFrame(parseInt(slider.value, 10)); draw(); writeHash(); });
  speedSel.addEventListener("change", writeHash);
  document.getElementById("view-arm").addEventListener("click", () => { setView("arm"); draw(); writeHash(); });
  document.getElementById("view-rcm").addEventListener("click", () => { setView("rcm"); draw(); writeHash(); });
  window.addEventListener("keydown", (e) => {
    if (e.target && e.target.tagName === "SELECT") return;
    if (e.key === " ") { setPlaying(!playing); e.preventDefault(); }
    else if (e.key === "ArrowRight") { setPlaying(false); applyFrame(frame + 1); }
    else if (e.key === "ArrowLeft") { setPlaying(false); applyFrame(frame - 1); }
    else if (e.key === "a") setView("arm");
    else if (e.key === "r") setView("rcm");
    else return;
    draw(); writeHash();
  });
  window.addEventListener("hashchange", () => { readHash(); draw(); });
  window.addEventListener("resize", () => {
    camera.aspect = window.innerWidth / window.innerHeight;
    camera.updateProjectionMatrix();
    renderer.setSize(window.innerWidth, window.innerHeight);
    setView(view);
    draw();
  });
  insetOn.addEventListener("change", () => { setView(view); draw(); writeHash(); });
  controls.addEventListener("change", draw);

  function tick(now) {
    if (!playing) { looping = false; return; }
    if (lastNow !== null) simTime += ((now - lastNow) / 1000) * parseFloat(speedSel.value);
    lastNow = now;
    let f = frame;
    while (f + 1 < nFrames && readT(f + 1) <= simTime) f++;
    if (f !== frame) applyFrame(f);
    if (frame >= nFrames - 1) { setPlaying(false); writeHash(); }
    draw();
    requestAnimationFrame(tick);
  }

  // ---------------------------------------------------------------- start, self-check
  // The check renders the ID pass from the whole-arm camera (arm pixels) and the RCM camera
  // (SDM pixels), whatever view the page opened at, then the requested view for the screen.
  readHash();
  const gl = renderer.getContext();
  const probe = new THREE.PerspectiveCamera(35, window.innerWidth / window.innerHeight, 0.001, 50);
  placeView(probe, "arm");
  const armView = countIds(probe);
  placeView(probe, "rcm");
  const rcmView = countIds(probe);
  draw();
  Object.assign(check.dataset, { armPx: armView.arm, unitPx: armView.unit, sdmPx: rcmView.sdm,
    sdmPxArmView: armView.sdm, view, frame, frames: nFrames, webgl: renderer.capabilities.isWebGL2 ? "2" : "1",
    triangles: renderer.info.render.triangles, modelTipGapMm: meta.model_tip_gap_mm,
    holes: holeObjects.length, removedShown: removedMesh ? removedMesh.count : -1,
    segments: nSeg, removedBySegment: shownBySegment.join(","), parts: meta.parts.length,
    traceParts: traceParts.length, pathParts: pathObjects.length / 2,
    readoutT: document.getElementById("r-t").textContent,
    violations: window.rcmsnakeViolations.length });
  const problems = [];
  if (!gl || gl.isContextLost()) problems.push("WebGL context lost");
  if (armView.arm === 0) problems.push("arm not drawn (0 px)");
  if (rcmView.sdm === 0) problems.push("SDM not drawn (0 px)");
  if (window.rcmsnakeViolations.length) problems.push("blocked request: " + window.rcmsnakeViolations.join("; "));
  if (window.rcmsnakeErrors.length) problems.push("script error: " + window.rcmsnakeErrors.join("; "));
  if (problems.length) fail(problems.join(", "));
  else { check.textContent = "ok"; check.dataset.state = "ok"; }
  started = true;
  setPlaying(playing);
}

main().catch((err) => fail((err && err.message) ? err.message : String(err)));
