# The belief servers on one NVIDIA GPU each, from the CUDA build of the image (docs/DEPLOYMENT.md, The image):
#   docker compose -f docker-compose.yml -f deploy/gpu/compose.gpu.yml up -d
# needs the NVIDIA Container Toolkit on the host. The robot runs from the same image, on the CPU.
x-gpu-server: &gpu-server
  build:
    args:
      TORCH_INDEX_URL: ${TORCH_INDEX_URL:-https://download.pytorch.org/whl/cu128}
  image: clasp-belief:cuda
  environment:
    CLASP_DEVICE: ${CLASP_DEVICE:-cuda}
  deploy:
    resources:
      reservations:
        devices:
          - driver: nvidia
            count: 1
            capabilities: [gpu]

services:
  server: *gpu-server
  server-2: *gpu-server
  sim:
    image: clasp-belief:cuda
