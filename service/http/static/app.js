// The depth page: upload or webcam -> POST /v1/depth?format=json -> colour map, colour bar, values under the
// cursor, a three.js point cloud, downloads. Everything shown from server data goes through textContent.
import * as THREE from "/static/vendor/three/three.module.min.js";

const $ = (id) => document.getElementById(id);
const MAX_POINTS = 80000;
// The service's magma fit (service/maps/codec.py): per channel, t in [0, 1] -> [0, 1], lowest power first.
const MAGMA = [
  [-0.002136485053939582, -0.000749655052795221, -0.005386127855323933],
  [0.2516605407371642, 0.6775232436837668, 2.494026599312351],
  [8.353717279216625, -3.577719514958484, 0.3144679030132573],
  [-27.66873308576866, 14.26473078096533, -13.64921318813922],
  [52.17613981234068, -27.94360607168351, 12.94416944238394],
  [-50.76852536473588, 29.04658282127291, 4.23415299384598],
  [18.65570506591883, -11.48977351997711, -5.601961508734096],
];

// three.js blends in linear light: the image's sRGB bytes go through this table first.
const SRGB_TO_LINEAR = Float32Array.from({ length: 256 }, (_, i) => {
  const c = i / 255;
  return c <= 0.04045 ? c / 12.92 : ((c + 0.055) / 1.055) ** 2.4;
});

const state = { image: null, result: null, offered: { formats: [], quantities: [] }, webcam: null };

function magma(t) {
  const c = Math.min(1, Math.max(0, t));
  const rgb = [0, 0, 0];
  for (let k = 0; k < 3; k++) {
    let v = 0;
    for (let p = MAGMA.length - 1; p >= 0; p--) v = v * c + MAGMA[p][k];
    rgb[k] = Math.round(Math.min(1, Math.max(0, v)) * 255);
  }
  return rgb;
}

function showError(message) {
  const el = $("error");
  el.textContent = message;
  el.hidden = !message;
}

function formatValue(v) {
  return Number(v).toPrecision(4);
}

async function errorDetail(response) {
  try {
    const body = await response.json();
    return typeof body.detail === "string" ? body.detail : JSON.stringify(body.detail);
  } catch {
    return response.statusText;
  }
}

// ---- What the server offers (the model, and the formats/quantities of POST /v1/depth).

function enumOf(openapi, name) {
  const params = openapi.paths?.["/v1/depth"]?.post?.parameters ?? [];
  const param = params.find((p) => p.name === name);
  if (!param) return [];
  const schema = param.schema ?? {};
  const ref = schema.$ref ?? schema.allOf?.[0]?.$ref;
  const target = ref ? openapi.components.schemas[ref.split("/").pop()] : schema;
  return target?.enum ?? [];
}

async function loadOffer() {
  const response = await fetch("/openapi.json");
  if (!response.ok) return;
  const openapi = await response.json();
  state.offered = { formats: enumOf(openapi, "format"), quantities: enumOf(openapi, "quantity") };
  const ply = state.offered.formats.includes("ply");
  $("download-ply").disabled = !ply;
  $("ply-note").hidden = ply;
  $("ply-note").textContent = ply ? "" : "this server does not offer format=ply yet";
  $("download-uncertainty").hidden = !state.offered.quantities.includes("uncertainty");
}

async function loadModel() {
  const response = await fetch("/v1/model");
  if (!response.ok) {
    $("model-info").textContent = `model not ready: ${await errorDetail(response)}`;
    return;
  }
  const model = await response.json();
  $("model-info").textContent =
    `${model.model_id} · ${model.trained ? "trained" : "untrained"} · ${model.provider} · ` +
    `network input ${model.net_width}×${model.net_height}`;
  showWarning(model.trained ? null : model.warning ?? "this model is untrained: its output means nothing");
}

function showWarning(text) {
  const el = $("warning");
  el.textContent = text ?? "";
  el.hidden = !text;
}

// ---- Requests.

function depthQuery(format, quantity) {
  const params = new URLSearchParams({ format });
  const focal = Number($("focal").value);
  if (quantity) {
    params.set("quantity", quantity);
  } else if (focal > 0) {
    params.set("quantity", "depth");
  }
  if (focal > 0) params.set("focal_px", String(focal));
  return `/v1/depth?${params}`;
}

async function postImage(url, image) {
  const form = new FormData();
  form.append("image", image, image.name ?? "frame.jpg");
  const response = await fetch(url, { method: "POST", body: form });
  if (!response.ok) throw new Error(`${response.status}: ${await errorDetail(response)}`);
  return response;
}

function decodeValues(base64, count) {
  const bytes = Uint8Array.from(atob(base64), (ch) => ch.charCodeAt(0));
  const view = new DataView(bytes.buffer);
  const values = new Float32Array(count);
  for (let i = 0; i < count; i++) values[i] = view.getFloat32(4 * i, true);
  return values;
}

async function estimate(image) {
  const response = await postImage(depthQuery("json"), image);
  const doc = await response.json();
  const header = (name) => response.headers.get(`X-MRM-${name}`);
  return {
    width: doc.width,
    height: doc.height,
    quantity: doc.quantity,
    unit: doc.unit,
    stats: doc.stats,
    values: decodeValues(doc.data_base64, doc.width * doc.height),
    focalPx: Number(header("Focal-Px")),
    focalSource: header("Focal-Source") ?? doc.focal_source,
    aspectStretch: header("Aspect-Stretch"),
    baselineM: Number(header("Baseline-M")),
    inferenceMs: header("Inference-Ms"),
    warning: header("Warning"),
  };
}

// ---- Drawing: the map, the colour bar, the point cloud.

function drawMap(result) {
  const canvas = $("map");
  canvas.width = result.width;
  canvas.height = result.height;
  const ctx = canvas.getContext("2d");
  const pixels = ctx.createImageData(result.width, result.height);
  const { min, max } = result.stats;
  const span = max > min ? max - min : 1;
  for (let i = 0; i < result.values.length; i++) {
    const v = result.values[i];
    const rgb = Number.isFinite(v) && v > 0 && min !== null ? magma((v - min) / span) : [0, 0, 0];
    pixels.data.set([rgb[0], rgb[1], rgb[2], 255], 4 * i);
  }
  ctx.putImageData(pixels, 0, 0);
}

function drawColorBar(result) {
  const bar = $("bar");
  const ctx = bar.getContext("2d");
  const pixels = ctx.createImageData(bar.width, 1);
  for (let x = 0; x < bar.width; x++) pixels.data.set([...magma(x / (bar.width - 1)), 255], 4 * x);
  ctx.putImageData(pixels, 0, 0);
  const { min, max } = result.stats;
  $("bar-min").textContent = min === null ? "–" : formatValue(min);
  $("bar-max").textContent = max === null ? "–" : formatValue(max);
  $("bar-min").dataset.value = String(min);
  $("bar-max").dataset.value = String(max);
  $("bar-unit").textContent = `${result.quantity} (${result.unit})`;
}

const cloud = { renderer: null, scene: null, camera: null, pivot: null, points: null, drag: null, spacing: null };

function initCloud() {
  const host = $("cloud");
  try {
    cloud.renderer = new THREE.WebGLRenderer({ antialias: false, preserveDrawingBuffer: true });
  } catch (error) {
    $("cloud-note").textContent = `no 3D view: WebGL is not available (${error.message})`;
    return;
  }
  cloud.renderer.setPixelRatio(window.devicePixelRatio);
  cloud.scene = new THREE.Scene();
  cloud.scene.background = new THREE.Color(0x111111);
  cloud.camera = new THREE.PerspectiveCamera(50, 1, 0.01, 10000);
  cloud.pivot = new THREE.Group();
  cloud.scene.add(cloud.pivot);
  host.append(cloud.renderer.domElement);
  const canvas = cloud.renderer.domElement;
  canvas.addEventListener("pointerdown", (e) => {
    cloud.drag = { x: e.clientX, y: e.clientY };
    canvas.setPointerCapture(e.pointerId);
  });
  canvas.addEventListener("pointerup", () => (cloud.drag = null));
  canvas.addEventListener("pointermove", rotateCloud);
  canvas.addEventListener("wheel", zoomCloud, { passive: false });
  window.addEventListener("resize", renderCloud);
}

function rotateCloud(event) {
  if (!cloud.drag) return;
  cloud.pivot.rotation.y += (event.clientX - cloud.drag.x) * 0.005;
  cloud.pivot.rotation.x += (event.clientY - cloud.drag.y) * 0.005;
  cloud.drag = { x: event.clientX, y: event.clientY };
  renderCloud();
}

function zoomCloud(event) {
  event.preventDefault();
  cloud.camera.position.z *= event.deltaY > 0 ? 1.1 : 1 / 1.1;
  renderCloud();
}

function renderCloud() {
  if (!cloud.renderer) return;
  const width = $("cloud").clientWidth;
  const height = Math.round(width * 0.5);
  cloud.renderer.setSize(width, height);
  cloud.camera.aspect = width / height;
  cloud.camera.updateProjectionMatrix();
  if (cloud.points) {
    // Screen pixels, not world units: points this far apart on screen leave no gaps at any depth.
    cloud.points.material.size = (1.6 * cloud.spacing.stride * height) / cloud.spacing.imageHeight;
  }
  cloud.renderer.render(cloud.scene, cloud.camera);
}

function depthAt(result, v) {
  if (!(Number.isFinite(v) && v > 0)) return NaN;
  return result.quantity === "depth" ? v : (result.focalPx * result.baselineM) / v;
}

// Back-projection, pinhole camera at the image centre: x = (u - cx) z / f, y = (v - cy) z / f.
function cloudPoints(result, colours) {
  const { width, height, focalPx: f } = result;
  const stride = Math.max(1, Math.ceil(Math.sqrt((width * height) / MAX_POINTS)));
  const cx = (width - 1) / 2;
  const cy = (height - 1) / 2;
  const positions = [];
  const rgb = [];
  for (let v = 0; v < height; v += stride) {
    for (let u = 0; u < width; u += stride) {
      const i = v * width + u;
      const z = depthAt(result, result.values[i]);
      if (!Number.isFinite(z)) continue;
      positions.push(((u - cx) * z) / f, (-(v - cy) * z) / f, -z);
      rgb.push(SRGB_TO_LINEAR[colours[4 * i]], SRGB_TO_LINEAR[colours[4 * i + 1]], SRGB_TO_LINEAR[colours[4 * i + 2]]);
    }
  }
  return { positions, rgb, stride };
}

function farLimit(positions) {
  const depths = [];
  for (let i = 2; i < positions.length; i += 3) depths.push(-positions[i]);
  depths.sort((a, b) => a - b);
  return { median: depths[Math.floor(depths.length / 2)] ?? 1, far: depths[Math.floor(depths.length * 0.95)] ?? 1 };
}

function drawCloud(result, colours) {
  if (!cloud.renderer) return;
  const { positions, rgb, stride } = cloudPoints(result, colours);
  const { median, far } = farLimit(positions);
  const geometry = new THREE.BufferGeometry();
  const keep = [];
  const keepRgb = [];
  for (let i = 0; i < positions.length; i += 3) {
    if (-positions[i + 2] > far) continue;
    keep.push(positions[i], positions[i + 1], positions[i + 2] + median);
    keepRgb.push(rgb[i], rgb[i + 1], rgb[i + 2]);
  }
  geometry.setAttribute("position", new THREE.Float32BufferAttribute(keep, 3));
  geometry.setAttribute("color", new THREE.Float32BufferAttribute(keepRgb, 3));
  if (cloud.points) {
    cloud.pivot.remove(cloud.points);
    cloud.points.geometry.dispose();
  }
  const material = new THREE.PointsMaterial({ vertexColors: true, sizeAttenuation: false });
  cloud.points = new THREE.Points(geometry, material);
  cloud.spacing = { stride, imageHeight: result.height };
  cloud.pivot.add(cloud.points);
  // Start where the camera stood: the pivot (the median depth) straight ahead, the image's field of view.
  cloud.camera.fov = (2 * Math.atan(result.height / 2 / result.focalPx) * 180) / Math.PI;
  cloud.camera.position.set(0, 0, median);
  cloud.camera.far = 4 * (far + median);
  renderCloud();
  $("cloud").dataset.points = String(keep.length / 3);
}

async function imagePixels(image, width, height) {
  const bitmap = await createImageBitmap(image);
  const canvas = new OffscreenCanvas(width, height);
  const ctx = canvas.getContext("2d");
  ctx.drawImage(bitmap, 0, 0, width, height);
  bitmap.close();
  return ctx.getImageData(0, 0, width, height).data;
}

// ---- One image through the whole page.

function showInput(image) {
  const img = $("input-image");
  if (img.src.startsWith("blob:")) URL.revokeObjectURL(img.src);
  img.src = URL.createObjectURL(image);
}

async function process(image) {
  const result = await estimate(image);
  state.image = image;
  state.result = result;
  showInput(image);
  drawMap(result);
  drawColorBar(result);
  drawCloud(result, await imagePixels(image, result.width, result.height));
  $("inference-ms").textContent = result.inferenceMs ?? "–";
  $("image-size").textContent = `${result.width}×${result.height}`;
  $("focal-used").textContent = formatValue(result.focalPx);
  $("focal-source").textContent = result.focalSource ?? "–";
  $("aspect-stretch").textContent = result.aspectStretch ?? "–";
  if (result.warning) showWarning(result.warning);
  $("result").hidden = false;
  renderCloud();
  updateDownloadUrls();
  document.body.dataset.state = "done";
}

async function processFile(file) {
  showError("");
  document.body.dataset.state = "working";
  try {
    await process(file);
  } catch (error) {
    document.body.dataset.state = "failed";
    showError(error.message);
  }
}

// ---- Interaction: the slider, the value under the cursor, downloads, the webcam.

function updateSlider() {
  const right = 100 - Number($("slider").value);
  $("after").style.clipPath = `inset(0 ${right}% 0 0)`;
}

function showHover(event) {
  const result = state.result;
  if (!result) return;
  const box = $("input-image").getBoundingClientRect();
  const u = Math.floor(((event.clientX - box.left) / box.width) * result.width);
  const v = Math.floor(((event.clientY - box.top) / box.height) * result.height);
  if (u < 0 || v < 0 || u >= result.width || v >= result.height) return;
  const value = result.values[v * result.width + u];
  const text = Number.isFinite(value) && value > 0 ? `${formatValue(value)} ${result.unit}` : "invalid";
  $("hover").textContent = `(${u}, ${v}): ${text}`;
}

function updateDownloadUrls() {
  for (const button of document.querySelectorAll("button.download")) {
    button.dataset.url = depthQuery(button.dataset.format, button.dataset.quantity);
  }
}

const EXTENSIONS = { png: "png", npy: "npy", ply: "ply" };

async function download(button) {
  if (!state.image) return;
  showError("");
  updateDownloadUrls();
  try {
    const response = await postImage(button.dataset.url, state.image);
    const link = document.createElement("a");
    link.href = URL.createObjectURL(await response.blob());
    const quantity = response.headers.get("X-MRM-Quantity") ?? "map";
    link.download = `${quantity}.${EXTENSIONS[button.dataset.format]}`;
    link.click();
    setTimeout(() => URL.revokeObjectURL(link.href), 60000);
  } catch (error) {
    showError(`download failed: ${error.message}`);
  }
}

async function webcamFrame(video) {
  const canvas = new OffscreenCanvas(video.videoWidth, video.videoHeight);
  canvas.getContext("2d").drawImage(video, 0, 0);
  const blob = await canvas.convertToBlob({ type: "image/jpeg", quality: 0.85 });
  return new File([blob], "frame.jpg", { type: "image/jpeg" });
}

async function webcamLoop(session) {
  const video = $("video");
  const started = performance.now();
  let frames = 0;
  while (state.webcam === session) {
    await process(await webcamFrame(video));
    frames += 1;
    const fps = frames / ((performance.now() - started) / 1000);
    $("fps").textContent = `${fps.toFixed(1)} frames/s`;
    $("fps").dataset.fps = fps.toFixed(3);
    $("fps").dataset.frames = String(frames);
  }
}

async function startWebcam() {
  const stream = await navigator.mediaDevices.getUserMedia({ video: { width: 640, height: 480 } });
  const video = $("video");
  video.srcObject = stream;
  await video.play();
  const session = { stream };
  state.webcam = session;
  $("webcam").textContent = "Stop webcam";
  $("fps").hidden = false;
  webcamLoop(session).catch((error) => {
    stopWebcam();
    showError(`webcam: ${error.message}`);
  });
}

function stopWebcam() {
  if (!state.webcam) return;
  for (const track of state.webcam.stream.getTracks()) track.stop();
  state.webcam = null;
  $("webcam").textContent = "Start webcam";
}

async function toggleWebcam() {
  showError("");
  if (state.webcam) {
    stopWebcam();
    return;
  }
  try {
    await startWebcam();
  } catch (error) {
    showError(`webcam: ${error.message}`);
  }
}

function wireUp() {
  $("file").addEventListener("change", (e) => e.target.files[0] && processFile(e.target.files[0]));
  const drop = $("drop");
  drop.addEventListener("dragover", (e) => {
    e.preventDefault();
    drop.classList.add("over");
  });
  drop.addEventListener("dragleave", () => drop.classList.remove("over"));
  drop.addEventListener("drop", (e) => {
    e.preventDefault();
    drop.classList.remove("over");
    const file = e.dataTransfer.files[0];
    if (file) processFile(file);
  });
  $("slider").addEventListener("input", updateSlider);
  $("compare").addEventListener("mousemove", showHover);
  $("focal").addEventListener("change", () => state.image && !state.webcam && processFile(state.image));
  $("webcam").addEventListener("click", toggleWebcam);
  for (const button of document.querySelectorAll("button.download")) {
    button.addEventListener("click", () => download(button));
  }
  updateSlider();
}

wireUp();
initCloud();
Promise.all([loadModel(), loadOffer()]).finally(() => (document.body.dataset.ready = "true"));
