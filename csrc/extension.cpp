// The Python module of the extension (depthformer._C prebuilt, depthformer_C when JIT-built). It
// holds no functions: importing it loads the shared library, whose static initialisers register
// the `depthformer::cuda_*` operators (epipolar_attention_ops.cpp) with the dispatcher; Python
// calls them through torch.ops.depthformer. Only Python.h is needed, not pybind11.
#include <Python.h>

#ifndef TORCH_EXTENSION_NAME
#error "TORCH_EXTENSION_NAME is defined by torch.utils.cpp_extension (setup.py or DEPTHFORMER_JIT=1)"
#endif

#define DEPTHFORMER_CONCAT_(a, b) a##b
#define DEPTHFORMER_CONCAT(a, b) DEPTHFORMER_CONCAT_(a, b)
#define DEPTHFORMER_STRING_(a) #a
#define DEPTHFORMER_STRING(a) DEPTHFORMER_STRING_(a)

extern "C" PyMODINIT_FUNC DEPTHFORMER_CONCAT(PyInit_, TORCH_EXTENSION_NAME)(void) {
  static PyModuleDef module = {
      PyModuleDef_HEAD_INIT,
      DEPTHFORMER_STRING(TORCH_EXTENSION_NAME),
      "CUDA kernels of the fused epipolar cross-attention (torch.ops.depthformer.cuda_*).",
      -1,
      nullptr,
  };
  return PyModule_Create(&module);
}
