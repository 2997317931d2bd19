#!/usr/bin/env bash
# Assembles a CPU-only libtorch 2.13.0 (what tch 0.26 needs) from the PyPI wheels into
# third_party/libtorch. Idempotent: returns at once when the folder is complete.
# A user-provided LIBTORCH (e.g. a CUDA build) wins: nothing is downloaded then.
set -euo pipefail

TORCH_VERSION=2.13.0
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
DEST="$ROOT/third_party/libtorch"
STAMP="$DEST/.complete-$TORCH_VERSION"

if [[ -n "${LIBTORCH:-}" && "$(realpath -m "$LIBTORCH")" != "$(realpath -m "$DEST")" ]]; then
    if [[ -d "$LIBTORCH/lib" && -d "$LIBTORCH/include" ]]; then
        echo "setup-libtorch: using LIBTORCH=$LIBTORCH"
        exit 0
    fi
    echo "setup-libtorch: LIBTORCH=$LIBTORCH has no lib/ and include/" >&2
    exit 1
fi

if [[ -f "$STAMP" ]]; then
    echo "setup-libtorch: $DEST is ready"
    exit 0
fi

for tool in python3 unzip cc; do
    command -v "$tool" >/dev/null || { echo "setup-libtorch: needs $tool" >&2; exit 1; }
done

WORK="$(mktemp -d)"
trap 'rm -rf "$WORK"' EXIT
cd "$WORK"
echo "setup-libtorch: downloading torch==$TORCH_VERSION and the CUDA runtime stubs from PyPI"
python3 -m pip download --quiet --no-deps --only-binary=:all: --dest wheels "torch==$TORCH_VERSION"
python3 -m pip download --quiet --no-deps --only-binary=:all: --dest wheels 'nvidia-cuda-runtime==13.0.*' 'nvidia-cuda-cupti==13.0.*'

unzip -q wheels/torch-*.whl 'torch/lib/*' 'torch/include/*' 'torch/share/*' -d torchwheel
for w in wheels/nvidia_cuda_runtime*.whl wheels/nvidia_cuda_cupti*.whl; do
    unzip -q -o "$w" -d nv
done

STAGE="$WORK/libtorch"
mkdir -p "$STAGE/lib"
mv torchwheel/torch/include torchwheel/torch/share "$STAGE/"
# CPU only: drop the CUDA, Python and NVSHMEM parts.
for f in torchwheel/torch/lib/*; do
    case "$(basename "$f")" in
        libtorch_cuda*|libc10_cuda*|libtorch_python*|libtorch_nvshmem*|libcaffe2_nvrtc*|libtorch.so) ;;
        *) mv "$f" "$STAGE/lib/" ;;
    esac
done
# libtorch_cpu needs these two at load time; they load fine without a GPU.
find nv -name 'libcudart.so.13*' -exec cp {} "$STAGE/lib/libcudart.so.13" \; -quit
find nv -name 'libcupti.so.13*' -exec cp {} "$STAGE/lib/libcupti.so.13" \; -quit
[[ -f "$STAGE/lib/libcudart.so.13" && -f "$STAGE/lib/libcupti.so.13" ]] || {
    echo "setup-libtorch: CUDA runtime libraries not found in the nvidia wheels" >&2; exit 1; }
# torch-sys links -ltorch: an empty libtorch.so that pulls in the CPU parts.
echo 'void auv_libtorch_stub(void) {}' > stub.c
cc -shared -fPIC -o "$STAGE/lib/libtorch.so" stub.c -Wl,--no-as-needed \
    -L"$STAGE/lib" -ltorch_cpu -lc10 -Wl,-rpath,'$ORIGIN'

# torch-sys checks this against the version it expects.
echo "$TORCH_VERSION+cpu" > "$STAGE/build-version"

rm -rf "$DEST"
mkdir -p "$(dirname "$DEST")"
mv "$STAGE" "$DEST"
touch "$STAMP"
echo "setup-libtorch: installed into $DEST ($(du -sh "$DEST" | cut -f1))"
