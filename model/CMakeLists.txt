add_library(covar_model arena.cpp gemm.cpp layers.cpp conv1d.cpp attention.cpp blocks.cpp heads.cpp keypoints.cpp text.cpp covar.cpp flow.cpp refine.cpp plan.cpp)
target_link_libraries(covar_model PUBLIC covar_core Eigen3::Eigen)
