/* limbscan 3D viewer: mounts the meshes that limbscan.viewer.viewer_html() queued in
   window.limbscanViewers (base64 Float32 positions, Uint16/Uint32 indices, optional
   Uint8 sRGB vertex colours) with three.js (LimbscanThree, see three-viewer.min.js).
   Nothing is fetched: everything comes from the page. */
(function () {
  "use strict";
  var T = window.LimbscanThree;

  function bytes(b64) {
    var s = atob(b64), out = new Uint8Array(s.length);
    for (var i = 0; i < s.length; i++) out[i] = s.charCodeAt(i);
    return out.buffer;
  }

  function srgbToLinear(u8) {
    var lut = new Float32Array(256), out = new Float32Array(u8.length);
    for (var i = 0; i < 256; i++) {
      var c = i / 255;
      lut[i] = c <= 0.04045 ? c / 12.92 : Math.pow((c + 0.055) / 1.055, 2.4);
    }
    for (var j = 0; j < u8.length; j++) out[j] = lut[u8[j]];
    return out;
  }

  function fail(box, text) {
    var p = document.createElement("p");
    p.className = "limbscan-viewer-error";
    p.textContent = text;
    box.appendChild(p);
    box.setAttribute("data-state", "failed");
  }

  function mount(spec) {
    var box = document.getElementById(spec.id);
    if (!box || box.getAttribute("data-state") === "rendered") return;
    var stage = box.querySelector(".limbscan-viewer-canvas");
    if (!T) return fail(box, "3D viewer: the three.js library is missing from this page.");
    var renderer;
    try {
      renderer = new T.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
    } catch (e) {
      return fail(box, "3D viewer: this browser has no WebGL (" + e.message + ").");
    }
    renderer.outputColorSpace = T.SRGBColorSpace;
    renderer.setPixelRatio(window.devicePixelRatio || 1);
    renderer.setClearColor(new T.Color(spec.background), 1);
    stage.appendChild(renderer.domElement);

    var geometry = new T.BufferGeometry();
    geometry.setAttribute("position", new T.BufferAttribute(new Float32Array(bytes(spec.positions)), 3));
    var index = spec.index_bits === 16 ? new Uint16Array(bytes(spec.indices))
                                       : new Uint32Array(bytes(spec.indices));
    geometry.setIndex(new T.BufferAttribute(index, 1));
    geometry.computeVertexNormals();
    var material = new T.MeshStandardMaterial({ roughness: 0.75, metalness: 0.0, side: T.DoubleSide });
    if (spec.colors) {
      geometry.setAttribute("color", new T.BufferAttribute(srgbToLinear(new Uint8Array(bytes(spec.colors))), 3));
      material.vertexColors = true;
    } else {
      material.color = new T.Color(spec.color);
    }
    var scene = new T.Scene();
    scene.add(new T.Mesh(geometry, material));
    scene.add(new T.HemisphereLight(0xffffff, 0x666677, 2.0));
    var camera = new T.PerspectiveCamera(35, 1, 0.1, 1e6);
    camera.up.set(spec.up[0], spec.up[1], spec.up[2]);
    var headlight = new T.DirectionalLight(0xffffff, 2.0);
    headlight.position.set(0.3, 0.6, 1.0);
    camera.add(headlight);
    scene.add(camera);

    geometry.computeBoundingSphere();
    var sphere = geometry.boundingSphere, centre = sphere.center.clone();
    var radius = Math.max(sphere.radius, 1e-6);
    var controls = new T.OrbitControls(camera, renderer.domElement);
    function home() {
      var d = radius / Math.sin((camera.fov * Math.PI) / 360) * 1.05;
      var v = new T.Vector3(spec.view[0], spec.view[1], spec.view[2]).normalize();
      camera.position.copy(centre).addScaledVector(v, d);
      camera.near = d / 100;
      camera.far = d * 100;
      controls.target.copy(centre);
      camera.updateProjectionMatrix();
      controls.update();
    }
    function draw() { renderer.render(scene, camera); }
    function resize() {
      var w = Math.max(stage.clientWidth, 50), h = Math.max(stage.clientHeight, 50);
      renderer.setSize(w, h, false);
      renderer.domElement.style.width = "100%";
      renderer.domElement.style.height = "100%";
      camera.aspect = w / h;
      camera.updateProjectionMatrix();
      draw();
    }
    controls.addEventListener("change", draw);
    renderer.domElement.addEventListener("dblclick", function () { home(); draw(); });
    home();
    resize();
    if (window.ResizeObserver) new ResizeObserver(resize).observe(stage);
    box.setAttribute("data-state", "rendered");
  }

  var queued = window.limbscanViewers || [];
  window.limbscanViewers = { push: mount };
  function start() { for (var i = 0; i < queued.length; i++) mount(queued[i]); }
  if (document.readyState === "loading") document.addEventListener("DOMContentLoaded", start);
  else start();
})();
