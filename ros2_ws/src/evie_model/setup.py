from glob import glob

from setuptools import find_packages, setup

package_name = 'evie_model'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/models', glob('models/*.yaml')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='EVIE developers',
    maintainer_email='evie-dev@example.com',
    description='ROS-free model layer of EVIE: the model forms, their file, the plant physics',
    license='Apache-2.0',
)
