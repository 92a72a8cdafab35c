"use strict";
// Images for the API, made in the browser: the API takes only 8-bit RGB PNGs (docs/wire.md), and a
// canvas encodes RGBA, so the pixels are written into a PNG here (stored, uncompressed deflate: the
// images are model-sized, tens of kilobytes at most).

const PNG = (() => {
  const CRC_TABLE = new Uint32Array(256).map((_, n) => {
    let c = n;
    for (let k = 0; k < 8; k++) c = c & 1 ? 0xedb88320 ^ (c >>> 1) : c >>> 1;
    return c >>> 0;
  });

  function crc32(bytes) {
    let c = 0xffffffff;
    for (const b of bytes) c = CRC_TABLE[(c ^ b) & 0xff] ^ (c >>> 8);
    return (c ^ 0xffffffff) >>> 0;
  }

  function adler32(bytes) {
    let a = 1, b = 0;
    for (const x of bytes) { a = (a + x) % 65521; b = (b + a) % 65521; }
    return ((b << 16) | a) >>> 0;
  }

  function u32(value) { return [(value >>> 24) & 255, (value >>> 16) & 255, (value >>> 8) & 255, value & 255]; }

  function chunk(type, data) {
    const body = new Uint8Array(4 + data.length);
    body.set([...type].map((c) => c.charCodeAt(0)));
    body.set(data, 4);
    return [...u32(data.length), ...body, ...u32(crc32(body))];
  }

  function zlibStored(raw) {
    const out = [0x78, 0x01];
    for (let start = 0; start < raw.length || start === 0; start += 65535) {
      const part = raw.subarray(start, start + 65535);
      const last = start + 65535 >= raw.length ? 1 : 0;
      out.push(last, part.length & 255, part.length >>> 8, ~part.length & 255, (~part.length >>> 8) & 255);
      for (const b of part) out.push(b);
      if (last) break;
    }
    out.push(...u32(adler32(raw)));
    return Uint8Array.from(out);
  }

  // rgb: Uint8Array of width * height * 3 -> the PNG's bytes.
  function encode(width, height, rgb) {
    const raw = new Uint8Array((width * 3 + 1) * height);
    for (let y = 0; y < height; y++) raw.set(rgb.subarray(y * width * 3, (y + 1) * width * 3), y * (width * 3 + 1) + 1);
    const header = Uint8Array.from([...u32(width), ...u32(height), 8, 2, 0, 0, 0]);
    const signature = [137, 80, 78, 71, 13, 10, 26, 10];
    return Uint8Array.from([...signature, ...chunk("IHDR", header), ...chunk("IDAT", zlibStored(raw)), ...chunk("IEND", new Uint8Array(0))]);
  }

  function base64(bytes) {
    let text = "";
    for (let i = 0; i < bytes.length; i += 8192) text += String.fromCharCode(...bytes.subarray(i, i + 8192));
    return btoa(text);
  }

  // A file the user picked -> base64 RGB PNG, scaled to size x size when `size` is given. No colour
  // conversion: the pixels are the file's, as a dataset frame's would be.
  async function fromFile(file, size) {
    let bitmap;
    try {
      bitmap = await createImageBitmap(file, { colorSpaceConversion: "none", premultiplyAlpha: "none" });
    } catch (_) {
      throw new Error(`${file.name}: not an image this browser can decode`);
    }
    const width = size || bitmap.width, height = size || bitmap.height;
    const canvas = document.createElement("canvas");
    canvas.width = width;
    canvas.height = height;
    const context = canvas.getContext("2d");
    context.imageSmoothingQuality = "high";
    context.drawImage(bitmap, 0, 0, width, height);
    const rgba = context.getImageData(0, 0, width, height).data;
    const rgb = new Uint8Array(width * height * 3);
    for (let i = 0, j = 0; i < rgba.length; i += 4, j += 3) { rgb[j] = rgba[i]; rgb[j + 1] = rgba[i + 1]; rgb[j + 2] = rgba[i + 2]; }
    return { width, height, png: base64(encode(width, height, rgb)) };
  }

  return { encode, base64, fromFile, dataUrl: (b64) => `data:image/png;base64,${b64}` };
})();
