"""Native parts of infer_cuda: build flags, the CUDA sources compiling without warnings, the host
program's file handling (its --dry-run needs no GPU), and kernel == emulator where a GPU exists."""
from __future__ import annotations

import json
import os
import subprocess

import numpy as np
import pytest

from infer_cuda import build, emulator as emu, kernel
from bench.synthetic import random_export, special_direction_pairs


@pytest.fixture(scope="module")
def export(tmp_path_factory):
    return random_export(tmp_path_factory.mktemp("native") / "exp", seed=2, resolution=16, hd_resolution=8)


def test_cpu_build_flags_and_isas():
    assert "-ffp-contract=off" in build.CXX_FLAGS and "-Werror" in build.CXX_FLAGS
    assert "-fmad=false" in build.NVCC_FLAGS
    assert build.build_cpu().is_file()
    isas = emu.supported_isas()
    assert "scalar" in isas


needs_nvcc = pytest.mark.skipif(build.nvcc_path() is None, reason="nvcc not installed")


@pytest.fixture(scope="module")
def binary(tmp_path_factory):
    if build.nvcc_path() is None:
        pytest.skip("nvcc not installed")
    # A warning fails the build (BuildError): a current stamp means these exact sources and
    # flags compiled with empty compiler output. On a GPU machine, and wherever make cuda
    # already built it, that is the three-arch program; without a GPU the suite compiles one
    # instance of each kernel for sm_90 (build_cuda(compile_check=True): every line of the
    # source compiled and warning-checked) into a temporary folder; all widths and variants
    # for three archs cost about 5 minutes of nvcc here.
    # conftest starts that compile with the session, so it overlaps the other tests.
    if kernel.gpu_available() or build.CUDA.is_current():
        return build.build_cuda()
    from conftest import background_cuda_build
    started = background_cuda_build()
    if started is None:
        return build.build_cuda(archs=("90",), output=tmp_path_factory.mktemp("cuda") / "qtp_infer",
                                compile_check=True)
    path, failure = started
    if failure is not None:
        pytest.fail(f"the CUDA sources do not compile cleanly for sm_90:\n{failure}")
    return path


def _run(binary, *args):
    return subprocess.run([str(binary), *map(str, args)], capture_output=True, text=True, timeout=60)


@needs_nvcc
def test_cuda_flags_cover_archs():
    flags = " ".join(build.cuda_flags())
    for a in ("80", "89", "90"):
        assert f"arch=compute_{a},code=sm_{a}" in flags
    assert "-Werror" in flags


@needs_nvcc
def test_dry_run_reads_export_and_input(binary, export, tmp_path):
    em = emu.load(export)
    packed = kernel.pack_inputs(np.zeros((7, 2)), np.full((7, 2), 0.5), np.ones((7, 2)))
    kernel.write_input(tmp_path / "in.qtpin", packed)
    r = _run(binary, "--export", export, "--input", tmp_path / "in.qtpin", "--output", tmp_path / "o", "--dry-run")
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    model = em.model.model_json
    assert info["inv_s_in_bits"] == [e["inv_s_in_hex"] for e in model["layers"]]
    assert info["deq_bits"] == [e["deq_hex"] for e in model["layers"]]
    assert info["planes"] == {"u": [16, 16], "h": [8, 8], "d": [8, 8]} and info["n_input"] == 7
    assert info["weights_bytes"] == 2912 and not (tmp_path / "o").exists()
    assert info["out_space"] == 0


@needs_nvcc
@pytest.mark.parametrize("space", ["log1p", "sqrt"])
def test_dry_run_reads_output_space(binary, tmp_path, space):
    """QTP_OUTPUT_SPACE (a sqrt export) and the older QTP_OUTPUT_LOG1P (linear and log1p) both
    reach the kernel's parameters."""
    ex = random_export(tmp_path / "exp", seed=4, resolution=16, hd_resolution=8, output_space=space)
    kernel.write_input(tmp_path / "in.qtpin", kernel.pack_inputs(np.zeros((3, 2)), np.zeros((3, 2)),
                                                                 np.zeros((3, 2))))
    r = _run(binary, "--export", ex, "--input", tmp_path / "in.qtpin", "--output", tmp_path / "o", "--dry-run")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["out_space"] == {"log1p": 1, "sqrt": 2}[space]


@needs_nvcc
@pytest.mark.parametrize("case,needle", [
    ("no_weights", "weights.i8"), ("short_plane", "plane_d.f32"), ("header_define", "quant_params.h"),
    ("bad_magic", "in.qtpin"), ("bad_count", "in.qtpin"), ("bad_option", "--bogus"),
    ("short_lut", "synth_lut.f32"),
])
def test_dry_run_refuses_bad_files(binary, export, tmp_path, case, needle):
    import shutil
    exp = tmp_path / "exp"
    shutil.copytree(export, exp)
    inp = tmp_path / "in.qtpin"
    kernel.write_input(inp, kernel.pack_inputs(np.zeros((3, 2)), np.zeros((3, 2)), np.zeros((3, 2))))
    extra = []
    if case == "no_weights":
        (exp / "weights.i8").unlink()
    elif case == "short_plane":
        (exp / "plane_d.f32").write_bytes((exp / "plane_d.f32").read_bytes()[:-16])
    elif case == "header_define":
        t = (exp / "quant_params.h").read_text().replace("#define QTP_DEQ_2_17_BITS", "#define QTP_DEQ_2_X_BITS")
        (exp / "quant_params.h").write_text(t)
    elif case == "bad_magic":
        b = bytearray(inp.read_bytes())
        b[0] = ord("X")
        inp.write_bytes(bytes(b))
    elif case == "bad_count":
        inp.write_bytes(inp.read_bytes() + b"\0\0")
    elif case == "bad_option":
        extra = ["--bogus"]
    elif case == "short_lut":
        (exp / "synth_lut.f32").write_bytes((exp / "synth_lut.f32").read_bytes()[:-4])
    r = _run(binary, "--export", exp, "--input", inp, "--output", tmp_path / "o", "--dry-run", *extra)
    assert r.returncode == 2 and needle in r.stderr, (r.returncode, r.stderr)


def _edge_inputs(n=4000, seed=0):
    rng = np.random.default_rng(seed)
    uv = rng.uniform(-50, 50, (n, 2)).astype(np.float32)
    h2, d2 = (rng.uniform(-0.1, 1.1, (n, 2)).astype(np.float32) for _ in range(2))
    uv[:3] = [[np.nan, 0.25], [1e9, -np.inf], [0.999999, 0.0]]
    h2[:4] = [[np.nan, 0.5], [0.5, 0.5], [np.inf, 1.0], [0.0, 1.0]]
    d2[:2] = [[1.0 - 2 ** -24, 2 ** -17], [-0.0, 7e-6]]
    return uv, h2, d2


@pytest.mark.parametrize("packing", kernel.PACKINGS)
def test_input_file_round_trip(tmp_path, packing):
    uv, h2, d2 = _edge_inputs()
    packed = kernel.pack_inputs(uv, h2, d2, packing)
    kernel.write_input(tmp_path / "x", packed)
    b = (tmp_path / "x").read_bytes()
    assert b[:8] == kernel.INPUT_MAGIC[packing] and int.from_bytes(b[8:16], "little") == len(uv)
    assert len(b) == 16 + kernel.RECORD_BYTES[packing] * len(uv)
    u2, h22, d22 = kernel.unpack_inputs(packed)
    if packing == "fp32":
        assert all(np.array_equal(a.view(np.uint32), b_.view(np.uint32)) for a, b_ in ((u2, uv), (h22, h2), (d22, d2)))
    elif packing == "fp16":
        assert np.array_equal(d22, d2.astype(np.float16).astype(np.float32))
    else:
        # uv exact; squares on the 1/65535 lattice, clamped, non-finite at the pole's 0.5.
        assert np.array_equal(u2.view(np.uint32), uv.view(np.uint32))
        fin = np.isfinite(h2)
        assert np.max(np.abs(h22[fin] - np.clip(h2[fin], 0, 1))) <= 0.5 / 65535 + 1e-7
        assert np.all(np.abs(h22[~fin] - 0.5) <= 1e-5) and h22.min() >= 0 and h22.max() <= 1


@needs_nvcc
@pytest.mark.parametrize("packing", kernel.PACKINGS)
def test_kernel_decodes_packed_inputs_like_the_emulator(binary, export, tmp_path, packing):
    """qtp_infer --dry-run --decode-out: the kernel's own decode_input, run on the host, gives
    the bytes of kernel.unpack_inputs, which is what the emulator is given."""
    packed = kernel.pack_inputs(*_edge_inputs(seed=1), packing)
    kernel.write_input(tmp_path / "in.qtpin", packed)
    r = _run(binary, "--export", export, "--input", tmp_path / "in.qtpin", "--output", tmp_path / "o",
             "--dry-run", "--decode-out", tmp_path / "dec.f32")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["packing"] == packing
    got = np.fromfile(tmp_path / "dec.f32", dtype="<f4").reshape(-1, 6)
    want = np.concatenate(kernel.unpack_inputs(packed), axis=1)
    assert np.array_equal(got.view(np.uint32), want.view(np.uint32))


def _edge_directions(seed: int = 0, n: int = 4099):
    """uv, wo, wi [n] float32 with the defined edge cases first: zero, non-finite, overflowing
    and subnormal vectors, wo = ±wi, mirrored pairs (h at the pole), grazing and below-horizon."""
    rng = np.random.default_rng(seed)
    uv = rng.uniform(-2, 2, (n, 2)).astype(np.float32)
    wo = rng.normal(size=(n, 3)).astype(np.float32)
    wi = rng.normal(size=(n, 3)).astype(np.float32)
    so, si = special_direction_pairs()
    wo[:len(so)], wi[:len(si)] = so, si
    return uv, wo, wi


@pytest.mark.parametrize("lift", ("orthographic", "equal_area"))
def test_direction_input_file_round_trip(tmp_path, lift):
    uv, wo, wi = _edge_directions()
    packed = kernel.pack_directions(uv, wo, wi)
    kernel.write_input(tmp_path / "x", packed)
    b = (tmp_path / "x").read_bytes()
    assert b[:8] == b"QTPINDIR" and len(b) == 16 + 32 * len(uv)
    assert np.array_equal(np.frombuffer(b, "<f4", offset=16).reshape(-1, 8).view(np.uint32), packed.view(np.uint32))
    u2, h2, d2 = kernel.unpack_inputs(packed, lift)
    from pipeline.reference import network_inputs
    want = network_inputs(wo, wi, lift)
    assert np.array_equal(u2.view(np.uint32), uv.view(np.uint32))
    assert np.array_equal(h2.view(np.uint32), want[0].view(np.uint32))
    assert np.array_equal(d2.view(np.uint32), want[1].view(np.uint32))
    with pytest.raises(ValueError, match="lift"):
        kernel.unpack_inputs(packed)


@needs_nvcc
@pytest.mark.parametrize("lift", ("orthographic", "equal_area"))
def test_kernel_maps_directions_like_the_emulator(binary, export, tmp_path, lift):
    """The dirs packing: decode_input maps (wo, wi) on the host by the same function as on the
    GPU; its (h2, d2) are the bytes of reference.network_inputs, edge cases included."""
    packed = kernel.pack_directions(*_edge_directions(seed=3))
    kernel.write_input(tmp_path / "in.qtpin", packed)
    r = _run(binary, "--export", export, "--input", tmp_path / "in.qtpin", "--output", tmp_path / "o",
             "--dry-run", "--decode-out", tmp_path / "dec.f32", "--lift", lift)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["packing"] == "dirs"
    got = np.fromfile(tmp_path / "dec.f32", dtype="<f4").reshape(-1, 6)
    want = np.concatenate(kernel.unpack_inputs(packed, lift), axis=1)
    assert np.array_equal(got.view(np.uint32), want.view(np.uint32))
    r = _run(binary, "--export", export, "--input", tmp_path / "in.qtpin", "--output", tmp_path / "o", "--dry-run")
    assert r.returncode == 2 and "needs --lift" in r.stderr


@pytest.mark.skipif(not kernel.gpu_available(), reason="no NVIDIA GPU: the CPU suite checks the contract via the emulator")
@pytest.mark.parametrize("which", kernel.KERNELS)
def test_kernel_from_directions_equals_emulator(binary, export, which):
    uv, wo, wi = _edge_directions(seed=4, n=(1 << 20) + 5)    # not a whole number of warps
    em = emu.load(export)
    rgb, _ = kernel.run_kernel(export, kernel.pack_directions(uv, wo, wi), repeats=1, warmup=0, lift=em.lift,
                               kernel=which)
    assert np.array_equal(rgb.view(np.uint32), em.evaluate(uv, wo, wi).view(np.uint32))


@needs_nvcc
def test_kernel_option(binary, export):
    r = _run(binary, "--export", export, "--dry-run", "--kernel", "mma")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["dry_run"] is True
    r = _run(binary, "--export", export, "--dry-run", "--kernel", "wmma")
    assert r.returncode == 2 and "--kernel must be dp4a or mma" in r.stderr


@pytest.mark.skipif(not kernel.gpu_available(), reason="no NVIDIA GPU: the CPU suite checks the contract via the emulator")
@pytest.mark.parametrize("which", kernel.KERNELS)
@pytest.mark.parametrize("dequant", emu.DEQUANTS)
@pytest.mark.parametrize("packing", kernel.PACKINGS)
def test_kernel_equals_emulator(binary, export, dequant, packing, which):
    rng = np.random.default_rng(1)
    n = 1 << 20
    packed = kernel.pack_inputs(rng.uniform(-3, 3, (n, 2)), rng.uniform(0, 1, (n, 2)), rng.uniform(0, 1, (n, 2)),
                                packing)
    rgb, _ = kernel.run_kernel(export, packed, dequant=dequant, repeats=1, warmup=0, kernel=which)
    ref = emu.load(export).infer(*kernel.unpack_inputs(packed), dequant=dequant)
    assert np.array_equal(rgb.view(np.uint32), ref.view(np.uint32))


@pytest.mark.skipif(not kernel.gpu_available(), reason="no NVIDIA GPU: the CPU suite checks the contract via the emulator")
def test_kernel_synthesis_equals_emulator(binary, export):
    rng = np.random.default_rng(2)
    n = 1 << 18
    packed = kernel.pack_inputs(rng.uniform(-6, 6, (n, 2)), rng.uniform(0, 1, (n, 2)), rng.uniform(0, 1, (n, 2)))
    rgb, _ = kernel.run_kernel(export, packed, repeats=1, warmup=0, synthesis=True)
    ref = emu.load(export, synthesis=True).infer(*kernel.unpack_inputs(packed))
    assert np.array_equal(rgb.view(np.uint32), ref.view(np.uint32))


@needs_nvcc
def test_dry_run_reads_synthesis_tables(binary, export, tmp_path):
    r = _run(binary, "--export", export, "--dry-run", "--synthesis")
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    syn = emu.load(export).model.model_json["synthesis"]
    assert info["format_version"] == 4 and info["synthesis"] is True and info["out_qmax"] == 127
    assert info["synthesis_tables"] == {"lut_size": syn["lut_size"], "offsets": syn["n_offsets"],
                                        "tile_scale_bits": syn["tile_scale_hex"]}
    v1 = random_export(tmp_path / "v1", seed=2, resolution=16, hd_resolution=8, format_version=1)
    r = _run(binary, "--export", v1, "--dry-run", "--synthesis")
    assert r.returncode == 2 and "format-2" in r.stderr
    wide = random_export(tmp_path / "wide", seed=2, resolution=16, hd_resolution=8, output_input_bits=11)
    r = _run(binary, "--export", wide, "--dry-run")
    assert r.returncode == 0 and json.loads(r.stdout)["out_qmax"] == 1023, r.stderr
    # Format 3 (one weight scale per layer): the host gives the layer's deq to every row.
    v3 = random_export(tmp_path / "v3", seed=2, resolution=16, hd_resolution=8, format_version=3)
    r = _run(binary, "--export", v3, "--dry-run")
    assert r.returncode == 0, r.stderr
    layers = emu.load(v3).model.model_json["layers"]
    assert json.loads(r.stdout)["deq_bits"] == [[e["deq_hex"]] * e["out"] for e in layers]


@pytest.mark.skipif(kernel.gpu_available(), reason="a GPU is present: gpu_check.sh runs for real there")
def test_gpu_check_says_no_gpu(tmp_path, capsys):
    from bench import gpu_check
    assert gpu_check.main(["--out", str(tmp_path / "g.json")]) == 3
    assert "no NVIDIA GPU" in capsys.readouterr().err and not (tmp_path / "g.json").exists()


def _host_cases(binary, tmp_path, hidden, which, n=1 << 14, spaces=("linear", "log1p", "sqrt"), bits=8):
    """Every output space, packing (and directions), dequant and synthesis on/off through
    `qtp_infer --host --kernel which`: the cases whose bytes differ from the emulator's (bits:
    the output layer's input)."""
    from pipeline.reference import layer_sizes

    uv, h2, d2 = _edge_inputs(n, seed=hidden)
    dirs = _edge_directions(seed=hidden, n=n)
    bad = []
    for space in spaces:
        exp = random_export(tmp_path / f"{space}_{bits}", seed=hidden + bits, resolution=16, hd_resolution=8,
                            output_space=space, sizes=layer_sizes(hidden), output_input_bits=bits)
        ems = {False: emu.load(exp), True: emu.load(exp, synthesis=True)}
        cases = [(p, kernel.pack_inputs(uv, h2, d2, p)) for p in kernel.PACKINGS]
        cases.append(("dirs", kernel.pack_directions(*dirs)))
        for packing, packed in cases:
            kernel.write_input(tmp_path / "in.qtpin", packed)
            for dequant in emu.DEQUANTS:
                for synth in (False, True):
                    args = ["--export", exp, "--input", tmp_path / "in.qtpin", "--output",
                            tmp_path / "out.qtpout", "--dequant", dequant, "--host", "--kernel", which]
                    args += ["--synthesis"] * synth + ["--lift", ems[False].lift] * (packing == "dirs")
                    r = _run(binary, *args)
                    assert r.returncode == 0, r.stderr
                    got = kernel.read_output(tmp_path / "out.qtpout")
                    if packing == "dirs":
                        want = ems[synth].evaluate(*dirs, dequant=dequant)
                    else:
                        want = ems[synth].infer(*kernel.unpack_inputs(packed), dequant=dequant)
                    if not np.array_equal(got.view(np.uint32), want.view(np.uint32)):
                        bad.append((space, packing, dequant, synth))
    return bad


# Samples a case in the suite (not a whole number of warps); BTF_HOST_SAMPLES=1000000 runs the
# same comparison at issue 33's 10⁶ a case (about 20 minutes on the 2-core machine).
HOST_SAMPLES = int(os.environ.get("BTF_HOST_SAMPLES", (1 << 14) + 5))


@needs_nvcc
@pytest.mark.parametrize("which", kernel.KERNELS)
@pytest.mark.parametrize("hidden", (16, 32, 64))
def test_host_compiled_kernel_path_equals_emulator(binary, tmp_path, hidden, which):
    """qtp_infer --host: the kernels' code compiled for the CPU gives the emulator's bytes for
    every output space, packing, dequant and synthesis on or off, non-finite and far-off inputs
    included, and from directions; 2¹⁴ + 5 samples a case (not a whole number of warps: the edge
    cases first; BTF_HOST_SAMPLES sets another count). dp4a: its per-sample qtp::infer_sample (feature fetch, quantize, the layers with
    a host __dp4a of PTX semantics, requantize, decode, the synthesis fetch). mma: a warp at a
    time, the lanes' fragments gathered and stored by the kernel's functions, the warp's mma.sync
    by a host model written from the PTX ISA's fragment table."""
    assert _host_cases(binary, tmp_path, hidden, which, n=HOST_SAMPLES) == []


@needs_nvcc
@pytest.mark.parametrize("which", kernel.KERNELS)
@pytest.mark.parametrize("hidden", (16, 32, 64))
def test_host_kernel_wide_output_input(binary, tmp_path, hidden, which):
    """The same comparison for a model whose output layer takes a 12-bit input (format 3,
    in_bits 12): the dp4a kernel's layer_wide and the mma kernel's int16 rows and per-lane output
    layer give the emulator's bytes; 2¹² + 5 samples a case."""
    assert _host_cases(binary, tmp_path, hidden, which, n=(1 << 12) + 5, bits=12) == []


@needs_nvcc
def test_a_wrong_fragment_layout_fails_on_the_cpu(tmp_path):
    """A test build whose C fragment swaps c1 and c2 (QTP_FRAG_SWAP_TEST: rows and columns of
    the accumulator exchanged, which the header's static_asserts do not see) must give the wrong
    bytes through the mma host model, and the dp4a path, which has no fragments, the right ones.
    Its host code at -O0 (8 s of nvcc here against 29 at -O3: it runs 600 samples a case)."""
    swapped = build.build_cuda(archs=("90",), output=tmp_path / "swap" / "qtp_infer", compile_check=True,
                               defines=("QTP_FRAG_SWAP_TEST=1",), host_opt="-O0")
    wrong = _host_cases(swapped, tmp_path, 32, "mma", n=600, spaces=("linear",))
    assert len(wrong) == 16, wrong                          # every case of the mma path
    assert _host_cases(swapped, tmp_path, 32, "dp4a", n=600, spaces=("linear",)) == []


@needs_nvcc
@pytest.mark.skipif(kernel.gpu_available(), reason="a GPU is present: gpu_check.sh runs for real there")
def test_gpu_check_dry_run(binary, tmp_path):
    """make gpu-check-dry: infer_cuda/gpu_check.sh --host runs the script's every comparison
    (both kernels, every packing, dequant, synthesis, directions, held-out inputs, the shell
    tracer's scenes) through the programs' --host mode of an sm_90 compile-check build (the
    suite's own, given with --program: make gpu-check-dry compiles one itself): the script
    itself works where no GPU is, and reports no differing value. A --program that is no
    program is one clear line."""
    out = tmp_path / "gpu_check_host.json"
    cmd = ["bash", "infer_cuda/gpu_check.sh", "--host", "--random", "1024", "--out", str(out)]
    r = subprocess.run(cmd + ["--program", str(binary)], cwd=build.HERE.parent, capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    res = json.loads(out.read_text())
    assert res["mode"].startswith("host") and res["total_differing_values"] == 0
    assert str(binary) in res["arch"]
    bad = subprocess.run(cmd + ["--program", str(tmp_path / "none")], cwd=build.HERE.parent,
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "not an executable file" in bad.stderr and "Traceback" not in bad.stderr
    runs = res["exports"]["synthetic_linear"]["random"]
    assert {"dp4a_fp32_fp32", "mma_unorm16_half_synthesis"} <= set(runs) and "frames" not in res
    assert res["shell_tracer"]["synthesized_8_two_level"]["differing_rays"] == 0
