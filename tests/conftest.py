import os
import warnings

# Tests run on the CPU with float32, as a user's laptop would.
os.environ.setdefault("JAX_PLATFORMS", "cpu")
warnings.filterwarnings("ignore", message=".*not actively being.*maintained")
