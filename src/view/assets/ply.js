// PLY reader for the vertex element: binary (either endianness) or ASCII, any scalar types, other elements
// (and list properties) skipped. Returns { count, columns: { name: Float32Array }, types: { name: type } }.

const TYPES = {
  char: ['Int8', 1], int8: ['Int8', 1], uchar: ['Uint8', 1], uint8: ['Uint8', 1],
  short: ['Int16', 2], int16: ['Int16', 2], ushort: ['Uint16', 2], uint16: ['Uint16', 2],
  int: ['Int32', 4], int32: ['Int32', 4], uint: ['Uint32', 4], uint32: ['Uint32', 4],
  float: ['Float32', 4], float32: ['Float32', 4], double: ['Float64', 8], float64: ['Float64', 8],
};

function parseHeader(bytes) {
  const text = new TextDecoder().decode(bytes.subarray(0, Math.min(bytes.length, 1 << 16)));
  const end = text.indexOf('end_header');
  if (!text.startsWith('ply') || end < 0) throw new Error('not a PLY file (no `ply` ... `end_header`)');
  let body = end + 'end_header'.length;
  while (text[body] === '\r' || text[body] === ' ') body++;
  if (text[body] === '\n') body++;
  const elements = [];
  let format = null;
  for (const line of text.slice(0, end).split(/\r?\n/)) {
    const t = line.trim().split(/\s+/);
    if (t[0] === 'format') format = t[1];
    else if (t[0] === 'element') elements.push({ name: t[1], count: parseInt(t[2], 10), props: [] });
    else if (t[0] === 'property') {
      const list = t[1] === 'list';
      const type = list ? t[3] : t[1];
      if (!TYPES[type] || (list && !TYPES[t[2]])) throw new Error(`unknown PLY property type in "${line}"`);
      elements[elements.length - 1].props.push({ name: t[t.length - 1], type, list: list ? t[2] : null });
    }
  }
  if (!['ascii', 'binary_little_endian', 'binary_big_endian'].includes(format)) throw new Error(`unknown PLY format ${format}`);
  return { format, elements, body };
}

// A reader of successive scalars from the body (ASCII tokens or binary values).
function scalarReader(bytes, format, offset) {
  if (format === 'ascii') {
    const tokens = new TextDecoder().decode(bytes.subarray(offset)).split(/\s+/).filter((s) => s.length);
    let i = 0;
    return () => {
      if (i >= tokens.length) throw new Error('PLY data ends early');
      return Number(tokens[i++]);
    };
  }
  const view = new DataView(bytes.buffer, bytes.byteOffset, bytes.byteLength);
  const little = format === 'binary_little_endian';
  let pos = offset;
  const readers = {}; // one closure per type, made once (this runs for every value of the file)
  for (const [name, [getter, size]] of Object.entries(TYPES)) {
    const get = DataView.prototype[`get${getter}`];
    readers[name] = () => {
      const v = get.call(view, pos, little); // throws RangeError past the end
      pos += size;
      return v;
    };
  }
  return (type) => readers[type]();
}

export function parsePly(buffer) {
  const bytes = new Uint8Array(buffer);
  const { format, elements, body } = parseHeader(bytes);
  const vertex = elements.find((e) => e.name === 'vertex');
  if (!vertex) throw new Error('PLY file has no vertex element');
  const next = scalarReader(bytes, format, body);
  try {
    return readVertices(elements, vertex, next);
  } catch (e) {
    throw new Error(`PLY data is cut short or malformed (${e.message})`);
  }
}

function readVertices(elements, vertex, next) {
  const columns = {}, types = {};
  for (const p of vertex.props) if (!p.list) { columns[p.name] = new Float32Array(vertex.count); types[p.name] = p.type; }
  for (const el of elements) {
    const keep = el === vertex;
    const cols = el.props.map((p) => (keep && !p.list ? columns[p.name] : null));
    for (let r = 0; r < el.count; r++) {
      for (let k = 0; k < el.props.length; k++) {
        const p = el.props[k];
        if (p.list) { for (let n = next(p.list); n > 0; n--) next(p.type); continue; }
        const v = next(p.type);
        if (cols[k]) cols[k][r] = v;
      }
    }
    if (keep) break;
  }
  return { count: vertex.count, columns, types };
}
